"""Docstring style with pydocstyle as ament_pep257 (Jazzy) checks it by default."""

import os

from pydocstyle import check
from pydocstyle.violations import Error
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKED_PATHS = ('impact_sim_ros', 'test', 'benchmarks', 'setup.py')
# ament_pep257's default convention 'ament': every pydocstyle check but these. Ignoring D212
# and not D213 means a multi-line docstring's summary starts on its second line.
AMENT_IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107',
                'D203', 'D212', 'D404']


def _python_files():
    """List the .py files to check, skipping directories named .* or _* (as ament_pep257)."""
    files = []
    for path in CHECKED_PATHS:
        full_path = os.path.join(ROOT, path)
        if os.path.isfile(full_path):
            files.append(full_path)
        for directory, subdirectories, names in os.walk(full_path):
            subdirectories[:] = sorted(
                name for name in subdirectories if not name.startswith(('.', '_')))
            files.extend(
                os.path.join(directory, name) for name in sorted(names) if name.endswith('.py'))
    return files


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    files = _python_files()
    assert files, 'no Python file found to check'
    problems = []
    for error in check(files, ignore=AMENT_IGNORE):
        if isinstance(error, Error):
            where = os.path.relpath(error.filename, ROOT)
            problems.append(f'{where}:{error.line} {error.definition}: {error.message}')
        else:
            problems.append(str(error))
    assert not problems, (
        f'Found {len(problems)} code style errors / warnings:\n' + '\n'.join(problems))
