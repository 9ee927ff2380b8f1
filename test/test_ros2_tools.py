"""
The real ROS 2 command-line tools against the package's nodes, as a ROS user types them.

Needs ``ros2`` on PATH: a ROS 2 Jazzy installation (``source /opt/ros/jazzy/setup.bash``), or
the tools from ``../shared/ros2-tools/`` (``install.sh DIR && source DIR/env.sh``; CI does
this). Without it every test here is skipped with that reason. The nodes are the package's
executables in this venv, found by ``ros2`` through ``AMENT_PREFIX_PATH``.
"""

import os
import shutil
import subprocess
import sys

import pytest
from ros_helpers import config_file, node_environment, start_closed_loop

ROS2 = shutil.which('ros2')
pytestmark = pytest.mark.skipif(
    ROS2 is None, reason='the ROS 2 command-line tools are not on PATH (source a Jazzy '
    'installation, or ../shared/ros2-tools/install.sh DIR && source DIR/env.sh)')
# Discovery without the daemon depends on timing (ros2-tools README): give it time.
SPIN = ('--no-daemon', '--spin-time', '3')
TIMEOUT = 60.0


def ros2(*arguments: str) -> subprocess.CompletedProcess:
    """Run ``ros2 ARGUMENTS`` in the test's ROS domain with this venv on the ament path."""
    env = node_environment()
    prefixes = [sys.prefix] + [entry for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(
        os.pathsep) if entry and entry != sys.prefix]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    return subprocess.run([ROS2, *arguments], env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)


def test_ros2_pkg_finds_the_executables():
    result = ros2('pkg', 'executables', 'impact_sim_ros')
    assert result.returncode == 0, result.stderr
    assert {line.split()[-1] for line in result.stdout.splitlines()} >= {
        'plant', 'controller', 'recorder'}


def test_ros2_param_describes_sets_and_refuses_with_the_reason(ros):
    start_closed_loop(ros, config_file(3), mode='lockstep')
    described = ros2('param', 'describe', '/controller', 'Kp', *SPIN)
    assert described.returncode == 0, described.stderr
    assert 'position gain (Kp in the paper) [N/m]' in described.stdout, described.stdout
    # The controller checks (13) with the plant's k1 = 10, which it took from the plant.
    k1 = ros2('param', 'get', '/controller', 'k1', *SPIN)
    assert 'Double value is: 10.0' in k1.stdout, k1.stdout + k1.stderr
    accepted = ros2('param', 'set', '/controller', 'Kp', '-5.0', *SPIN)
    assert 'Set parameter successful' in accepted.stdout, accepted.stdout + accepted.stderr
    # A refusal is printed on stderr, with the node's reason.
    refused = ros2('param', 'set', '/controller', 'Kp', '-100.0', *SPIN)
    assert 'Setting parameter failed: k1 + Kp > 0 (13) is violated' in refused.stderr, (
        refused.stdout + refused.stderr)
    integer = ros2('param', 'set', '/controller', 'Kp', '20', *SPIN)
    assert 'Kp must be of type float' in integer.stderr, integer.stdout + integer.stderr
    kept = ros2('param', 'get', '/controller', 'Kp', *SPIN)
    assert 'Double value is: -5.0' in kept.stdout, kept.stdout + kept.stderr


def test_ros2_service_call_pauses_and_resumes_the_plant(ros):
    start_closed_loop(ros, config_file(3), mode='lockstep')
    paused = ros2('service', 'call', '/plant/pause', 'std_srvs/srv/SetBool', '{data: true}')
    assert paused.returncode == 0, paused.stderr
    assert 'paused at t = ' in paused.stdout, paused.stdout
    resumed = ros2('service', 'call', '/plant/pause', 'std_srvs/srv/SetBool', '{data: false}')
    assert 'running at t = ' in resumed.stdout, resumed.stdout
