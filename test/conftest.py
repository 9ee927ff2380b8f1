"""
Shared fixtures, the DDS isolation of the node tests (ros_helpers.py), the hypothesis profile.

At configure time, before any test module imports rclpy, this session gets a random
``ROS_DOMAIN_ID`` (1..101) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in ``os.environ``;
every node subprocess gets them too (``ros_helpers.node_environment``). A session started
with SIGINT ignored (a background job of a shell without job control, as some CI runners
start it) catches SIGINT again: an ignored signal is inherited through exec, so every node
and child the tests start would ignore the SIGINT that the tests stop them with.

``launch/`` holds launch_testing tests: ``launch_test`` runs them (test_ros2_launch.py); pytest
collects them only where launch_testing's pytest plugin is, as in a ROS workspace.
"""

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys

from hypothesis import settings
import pytest
import ros_helpers
from ros_helpers import node_environment, REPO, ROS2_MISSING, VENV_PREFIX

# The property tests draw the same examples on every run, so a CI run is reproducible; the
# examples they once found stay pinned with @example. HYPOTHESIS_PROFILE=explore draws new
# ones (and keeps failures in .hypothesis/) to look for more.
settings.register_profile('ci', derandomize=True)
settings.register_profile('explore', derandomize=False)
settings.load_profile(os.environ.get('HYPOTHESIS_PROFILE', 'ci'))

if importlib.util.find_spec('launch_testing') is None:
    collect_ignore = ['launch']


def pytest_configure(config):
    config.ros_domain_id = ros_helpers.isolate_dds(os.environ)
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_report_header(config):
    return (f'ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID")} '
            f'ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")} '
            f'AMENT_PREFIX_PATH={os.environ.get("AMENT_PREFIX_PATH")}')


@pytest.fixture(scope='session')
def ros_context():
    """``rclpy.init()`` once for the whole session, ``rclpy.shutdown()`` at its end."""
    rclpy = pytest.importorskip('rclpy')
    rclpy.init()
    yield rclpy.get_default_context()
    rclpy.try_shutdown()


@pytest.fixture
def ros(ros_context, tmp_path):
    """Yield a probe harness spun by the test's wait loops; stop every process it started."""
    harness = ros_helpers.Harness(str(tmp_path))
    try:
        yield harness
    finally:
        harness.close()


@pytest.fixture(scope='session')
def workspace(tmp_path_factory):
    """Build the package with colcon; return the workspace directory."""
    root = tmp_path_factory.mktemp('colcon_ws')
    env = node_environment({'AMENT_PREFIX_PATH': VENV_PREFIX})
    env.pop('COLCON_PREFIX_PATH', None)
    result = subprocess.run(
        [sys.executable, '-m', 'colcon', '--log-base', str(root / 'log'), 'build',
         '--base-paths', REPO, '--build-base', str(root / 'build'),
         '--install-base', str(root / 'install')],
        cwd=root, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, f'colcon build failed:\n{result.stdout}\n{result.stderr}'
    return root


@pytest.fixture(scope='session')
def installed_env(workspace):
    """Return the environment after ``source install/setup.bash`` on top of the venv."""
    return _sourced_environment([workspace / 'install' / 'setup.bash'])


@pytest.fixture(scope='session')
def ros2_env(workspace):
    """
    Return a ROS user's shell: the ROS 2 tools' setup script, then ``install/setup.bash``.

    The tools' script is the one beside ``ros2``'s ``bin/`` folder: ``setup.bash`` of a Jazzy
    installation, ``env.sh`` of ``../shared/ros2-tools/``. Skips without ``ros2`` on PATH.
    """
    ros2 = shutil.which('ros2')
    if ros2 is None:
        pytest.skip(ROS2_MISSING)
    root = os.path.dirname(os.path.dirname(os.path.realpath(ros2)))
    scripts = [os.path.join(root, name) for name in ('setup.bash', 'env.sh')
               if os.path.isfile(os.path.join(root, name))]
    env = _sourced_environment([*scripts[:1], workspace / 'install' / 'setup.bash'])
    assert shutil.which('ros2', path=env['PATH']), env['PATH']
    return env


def _sourced_environment(scripts):
    """Return the environment after sourcing ``scripts`` in bash, on top of the venv."""
    base = node_environment({'AMENT_PREFIX_PATH': VENV_PREFIX})
    base.pop('PYTHONPATH', None)
    base.pop('COLCON_PREFIX_PATH', None)
    for script in scripts:
        assert os.path.isfile(script), script
    sources = ' && '.join(f'source "{script}"' for script in scripts)
    result = subprocess.run(
        ['bash', '-c', f'{sources} && "{sys.executable}" -c '
         '"import json, os; print(json.dumps(dict(os.environ)))"'],
        env=base, capture_output=True, text=True, timeout=60, check=True)
    env = json.loads(result.stdout.strip().splitlines()[-1])
    # The session's DDS isolation must survive the setup scripts.
    return node_environment(env)
