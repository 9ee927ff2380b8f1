"""flake8 with ament_flake8's configuration (setup.cfg [flake8]), as ament's test_flake8.py."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKED_PATHS = ('impact_sim_ros', 'test', 'benchmarks', 'setup.py')


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    paths = [path for path in CHECKED_PATHS if os.path.exists(os.path.join(ROOT, path))]
    result = subprocess.run(
        [sys.executable, '-m', 'flake8', '--config', 'setup.cfg', *paths],
        cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, (
        'Found code style errors / warnings:\n' + result.stdout + result.stderr)
