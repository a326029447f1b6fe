#!/usr/bin/env bash
# Run every benchmark of this folder, one after the other, and collect their results:
#
#   bash benchmarks/run_all.sh            # full run (bench_runtime.py alone: 11.5 min here)
#   bash benchmarks/run_all.sh --quick    # CI smoke run: each script's --quick (runtime: 71 s here)
#
# Results go to bench_results/ (or $LIPO_BENCH_OUT): <name>.json and <name>.log per script,
# motion.png for the motion benchmark's figure. A benchmark script that is not there yet is
# reported as missing and skipped; a script that fails makes this script exit non-zero after
# the others ran. A missed target is not a failure: each script prints it as MISSED.
# benchmarks/soak.py (many minutes of the real chain with fault injection) is not run here.
# $PYTHON picks the interpreter (default: the repository's .venv, else python3).
set -uo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo_root"

quick=()
for argument in "$@"; do
    case "$argument" in
        --quick) quick=(--quick) ;;
        -h|--help) sed -n '2,13p' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "run_all.sh: unknown argument '$argument' (only --quick)" >&2; exit 2 ;;
    esac
done

if [[ -n "${PYTHON:-}" ]]; then
    python="$PYTHON"
elif [[ -x "$repo_root/.venv/bin/python" ]]; then
    python="$repo_root/.venv/bin/python"
else
    python="python3"
fi
out_dir="${LIPO_BENCH_OUT:-$repo_root/bench_results}"
mkdir -p "$out_dir"

missing=()
failed=()
passed=()
logs=()
started=$SECONDS

# run_benchmark NAME SCRIPT [EXTRA ARGUMENTS...]
run_benchmark() {
    local name="$1" script="benchmarks/$2"
    shift 2
    if [[ ! -f "$script" ]]; then
        echo "=== $name: $script is missing, skipped"
        missing+=("$script")
        return
    fi
    echo "=== $name: $python $script ${quick[*]} --out $out_dir/$name.json $*"
    local begin=$SECONDS
    "$python" "$script" "${quick[@]}" --out "$out_dir/$name.json" "$@" 2>&1 \
        | tee "$out_dir/$name.log"
    local status=${PIPESTATUS[0]}
    logs+=("$out_dir/$name.log")
    echo "=== $name: exit $status after $((SECONDS - begin)) s"
    if [[ $status -ne 0 ]]; then
        failed+=("$script (exit $status)")
    else
        passed+=("$script")
    fi
}

motion_extra=(--plot "$out_dir/motion.png")
if [[ ${#quick[@]} -eq 0 ]]; then
    # The full run also checks how much the motion results hinge on the generator's choices.
    motion_extra+=(--sensitivity)
fi

run_benchmark qp bench_qp.py
run_benchmark motion bench_motion.py "${motion_extra[@]}"
run_benchmark runtime bench_runtime.py

echo
echo "=== all benchmarks: $((SECONDS - started)) s, results in $out_dir"
echo "ran:     ${passed[*]:-none}"
if [[ ${#missing[@]} -gt 0 ]]; then
    echo "missing: ${missing[*]}"
fi
if [[ ${#failed[@]} -gt 0 ]]; then
    echo "FAILED:  ${failed[*]}"
    exit 1
fi
if [[ ${#logs[@]} -gt 0 ]] && grep -q "MISSED" "${logs[@]}"; then
    echo "missed targets (see each log for why):"
    grep -h "MISSED" "${logs[@]}" | sed 's/^ */  /'
fi
exit 0
