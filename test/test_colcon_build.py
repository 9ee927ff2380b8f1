"""
``colcon build`` of this package, then its installed executables resolved as ``ros2 run`` does.

The package is built with the venv's colcon into a temporary workspace; the environment is the
one ``source install/setup.bash`` gives on top of the venv prefix; the installed ``plant`` and
``controller`` then close a lockstep loop that must reproduce the offline simulation.
"""

import json
import os
import subprocess
import sys

import pytest
from ros_helpers import (
    check_lockstep_run, config_file, PACKAGE, package_prefix, run_lockstep, VENV_PREFIX)

pytestmark = pytest.mark.ros

PROBE = r"""
import json, os, sys
from ament_index_python.packages import get_package_prefix, get_package_share_directory
import impact_sim_ros
import impact_sim_ros.ros.plant_node
print(json.dumps({
    'prefix': get_package_prefix('impact_sim_ros'),
    'share': get_package_share_directory('impact_sim_ros'),
    'module': impact_sim_ros.__file__,
    'plant_module': impact_sim_ros.ros.plant_node.__file__,
}))
"""


def test_install_layout_and_ament_index(workspace, installed_env):
    prefix = package_prefix(workspace)
    paths = installed_env['AMENT_PREFIX_PATH'].split(os.pathsep)
    assert paths[0] == prefix and VENV_PREFIX in paths, paths
    # Not from the repository: `python -c` puts the working directory first on sys.path.
    result = subprocess.run([sys.executable, '-c', PROBE], env=installed_env, cwd=workspace,
                            capture_output=True, text=True, timeout=60, check=True)
    found = json.loads(result.stdout.strip().splitlines()[-1])
    # ros2 run resolves <prefix>/lib/<package>/<executable> from the ament index.
    assert found['prefix'] == prefix
    for name in ('plant', 'controller'):
        executable = os.path.join(found['prefix'], 'lib', PACKAGE, name)
        assert os.path.isfile(executable) and os.access(executable, os.X_OK), executable
    share = found['share']
    assert share == os.path.join(prefix, 'share', PACKAGE)
    assert os.path.isfile(os.path.join(share, 'package.xml'))
    assert os.path.isfile(os.path.join(share, 'config', 'case3.yaml'))
    # The installed environment imports the installed package, not the repository's.
    for module in ('module', 'plant_module'):
        assert found[module].startswith(prefix + os.sep), found[module]


def test_installed_executable_imports_installed_package(workspace, installed_env):
    """Run the installed ``plant`` with ``python -v``: its modules come from the install."""
    prefix = package_prefix(workspace)
    plant = os.path.join(prefix, 'lib', PACKAGE, 'plant')
    env = dict(installed_env, PYTHONVERBOSE='1', PYTHONDONTWRITEBYTECODE='1')
    result = subprocess.run([plant, '--ros-args', '-p', 'm1:=-1.0'], env=env,
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode != 0
    assert 'plant: error: m1 = -1.0 must be > 0' in result.stderr
    package_dir = os.sep + PACKAGE + os.sep
    loaded = [line for line in result.stderr.splitlines()
              if line.startswith('# code object from') and package_dir in line]
    assert loaded, 'python -v reported no impact_sim_ros module'
    assert any('ros/plant_node.py' in line for line in loaded)
    outside = [line for line in loaded if prefix not in line]
    assert not outside, f'modules loaded from outside {prefix}: {outside[:5]}'


def test_installed_nodes_close_the_lockstep_loop(ros, workspace, installed_env):
    duration = 0.5
    prefix = package_prefix(workspace)
    params_file = os.path.join(prefix, 'share', PACKAGE, 'config', 'case3.yaml')
    loop = run_lockstep(ros, params_file, duration, prefix=prefix, env=installed_env)
    check_lockstep_run(loop, config_file(3), duration)
    for process in (loop.plant, loop.controller):
        assert process.argv[0].startswith(prefix + os.sep)
