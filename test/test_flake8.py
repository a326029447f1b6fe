# Copyright 2026 lipo_ros maintainers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""flake8 over the whole repository with ament_flake8's configuration (99 columns)."""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# colcon's output folders and mutmut's mutants/ hold copies of our sources; dot-folders (.venv)
# are skipped by ament_flake8 itself.
NOT_OURS = ['build', 'install', 'log', 'mutants']


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    # ament_flake8 walks the current directory, so run it from the repository root.
    monkeypatch.chdir(REPO_ROOT)
    rc, errors = main_with_errors(argv=['--exclude', *NOT_OURS])
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
