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

"""Docstring style (ament_pep257), plus required docstrings on the package's public API."""

from pathlib import Path

from ament_pep257.main import main
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
NOT_OURS = ['build', 'install', 'log', '.venv', 'mutants']
# The ament convention ignores the missing-docstring codes D100-D107. The team rule is that
# public modules, packages, classes, methods and functions of the package carry a docstring,
# so lipo_ros/ is checked for exactly these in a second pass (tests and tools are exempt).
MISSING_PUBLIC_DOCSTRING = ['D100', 'D101', 'D102', 'D103', 'D104']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    rc = main(argv=['.', 'test', '--exclude', *NOT_OURS])
    assert rc == 0, 'Found code style errors / warnings'


@pytest.mark.linter
@pytest.mark.pep257
def test_public_api_has_docstrings(monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    rc = main(argv=['lipo_ros', '--select', *MISSING_PUBLIC_DOCSTRING])
    assert rc == 0, 'Public modules, classes or functions of lipo_ros lack a docstring'
