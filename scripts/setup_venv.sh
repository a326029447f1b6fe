#!/usr/bin/env bash
# Create (or update) the project's virtual environment with everything needed to run lipo_ros
# from pip wheels and to run its tests: ROS 2 Jazzy (rclpy, interfaces, Fast DDS), numpy,
# scipy, osqp, the linters, colcon and the test/benchmark tools. Idempotent: a second run only
# checks that everything is installed.
#
#   scripts/setup_venv.sh                  # -> <repo>/.venv
#   LIPO_VENV=/tmp/venv scripts/setup_venv.sh
set -euo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${LIPO_VENV:-$repo_root/.venv}"

# Settings a developer's shell may carry from another ROS environment must not leak into the
# venv's interpreter (the ROS wheels re-exec Python once with their own library path).
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONPATH PYTHONHOME

pick_python() {
    local candidate
    for candidate in python3.11 python3.12 python3; do
        if command -v "$candidate" >/dev/null 2>&1 \
            && "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
            echo "$candidate"
            return 0
        fi
    done
    echo "setup_venv.sh: need Python >= 3.11 (python3.11 or python3.12) on PATH" >&2
    return 1
}

if ! "$venv/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    python="$(pick_python)"
    # A half-made or foreign folder is replaced rather than patched.
    rm -rf "$venv"
    "$python" -m venv "$venv"
fi

# pip's own chatter (and setuptools' editable-install banner) goes to a log that is shown
# only when a step fails, so a successful run prints one line.
log="$(mktemp "${TMPDIR:-/tmp}/lipo_setup_venv.XXXXXX.log")"
trap 'rm -f "$log"' EXIT
pip_install() {
    if ! "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$@" \
        >>"$log" 2>&1; then
        cat "$log" >&2
        echo "setup_venv.sh: pip install $* failed (output above)" >&2
        exit 1
    fi
}
pip_install --upgrade pip
pip_install -r "$repo_root/requirements-dev.txt"
# Editable, without dependencies (they come from the requirements files): the console scripts
# (smoother, demo, ...) appear in the venv's bin/ and `import lipo_ros` works from anywhere.
pip_install --no-deps --editable "$repo_root"

version="$("$venv/bin/python" -c 'import platform; print(platform.python_version())')"
echo "lipo_ros venv ready: $venv (Python $version)"
