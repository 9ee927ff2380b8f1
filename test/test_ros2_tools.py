"""
The real ROS 2 command-line tools against the package's nodes, as a ROS user types them.

Needs ``ros2`` on PATH: a ROS 2 Jazzy installation (``source /opt/ros/jazzy/setup.bash``), or
the tools from ``../shared/ros2-tools/`` (``install.sh DIR && source DIR/env.sh``; CI does
this). Without it every test here is skipped with that reason. The nodes are the package's
executables in this venv, found by ``ros2`` through ``AMENT_PREFIX_PATH``.
"""

import os
import re
import shutil
import subprocess
import sys
import time

import pytest
from ros_helpers import (
    config_file, last_stamp, node_environment, ROS2_MISSING, start_closed_loop, states_of, tick_ns)

ROS2 = shutil.which('ros2')
pytestmark = pytest.mark.skipif(ROS2 is None, reason=ROS2_MISSING)
# Discovery without the daemon depends on timing (ros2-tools README): give it time.
SPIN = ('--no-daemon', '--spin-time', '3')
TIMEOUT = 60.0


def _environment():
    env = node_environment()
    prefixes = [sys.prefix] + [entry for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(
        os.pathsep) if entry and entry != sys.prefix]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    return env


def ros2(*arguments: str) -> subprocess.CompletedProcess:
    """Run ``ros2 ARGUMENTS`` in the test's ROS domain with this venv on the ament path."""
    return subprocess.run([ROS2, *arguments], env=_environment(), capture_output=True,
                          text=True, timeout=TIMEOUT)


def ros2_spinning(ros, *arguments: str) -> subprocess.CompletedProcess:
    """Run ``ros2 ARGUMENTS`` as ``ros2`` does, the probe taking its messages meanwhile."""
    return ros.run([ROS2, *arguments], _environment(), TIMEOUT)


def test_ros2_pkg_finds_the_executables():
    result = ros2('pkg', 'executables', 'impact_sim_ros')
    assert result.returncode == 0, result.stderr
    assert {line.split()[-1] for line in result.stdout.splitlines()} >= {
        'plant', 'controller', 'recorder', 'scene'}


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


def _described(text):
    """Return {parameter: {field: value}} of ``ros2 param describe`` output."""
    described, current = {}, None
    for line in text.splitlines():
        key, _, value = line.strip().partition(': ')
        if key == 'Parameter name':
            current = described.setdefault(value, {})
        elif current is not None and value:
            current[key] = value
    return described


def test_ros2_param_describe_shows_unit_symbol_and_range(ros):
    start_closed_loop(ros, config_file(3), mode='realtime')
    plant, controller = ros.run_together([
        [ROS2, 'param', 'describe', '/plant', 'm1', 'k2', 'min_subscribers', *SPIN],
        [ROS2, 'param', 'describe', '/controller', 'Kp', *SPIN]], _environment(), TIMEOUT)
    for result in (plant, controller):
        assert result.returncode == 0, result.stdout + result.stderr
    described = {**_described(plant.stdout), **_described(controller.stdout)}
    assert described == {
        'm1': {'Type': 'double', 'Description': 'manipulator mass (m1 in the paper) [kg]; must '
               'be > 0', 'Min value': '0.0', 'Max value': '1.7976931348623157e+308'},
        'k2': {'Type': 'double', 'Description': 'wall spring constant (k2 in the paper) [N/m]; '
               'must be >= 0', 'Min value': '0.0', 'Max value': '1.7976931348623157e+308'},
        'min_subscribers': {'Type': 'integer', 'Description': 'state subscribers to wait for '
                            'before the loop starts; must be >= 0', 'Read only': 'true',
                            'Min value': '0', 'Max value': str(2 ** 62)},
        # Finite only: no range.
        'Kp': {'Type': 'double', 'Description': 'position gain (Kp in the paper) [N/m]'},
    }, plant.stdout + controller.stdout


def test_ros2_param_set_takes_effect_from_the_next_state(ros):
    from impact_sim_ros.model.control import control_force
    from impact_sim_ros.model.scenario import load_scenario

    gains = load_scenario(config_file(3)).gains
    new_gains = gains.replace(Kp=20.0)
    loop = start_closed_loop(ros, config_file(3), mode='realtime')
    ros.wait_until(lambda: len(loop.commands) >= 100, TIMEOUT, 'the realtime loop running')
    # The bounds in DDS's reception time (system clock), not in what the probe had taken:
    # on a loaded machine its Python lags DDS, and commands received before the response
    # were still waiting to be taken (CI: the switch 36 commands after such a count).
    set_at_ns = time.time_ns()
    result = ros2_spinning(ros, 'param', 'set', '/controller', 'Kp', '20.0', *SPIN)
    answered_at_ns = time.time_ns()
    assert 'Set parameter successful' in result.stdout, result.stdout + result.stderr
    # Every command DDS received up to the response is taken once a later one is (in order).
    ros.wait_until(lambda: loop.commands.messages
                   and loop.commands.messages[-1].received_ns > answered_at_ns,
                   TIMEOUT, 'a command received after the response')
    received = [entry.received_ns for entry in loop.commands.messages]
    before = sum(1 for ns in received if ns <= set_at_ns)
    after = sum(1 for ns in received if ns <= answered_at_ns)
    ros.wait_until(lambda: len(loop.commands) >= after + 100, TIMEOUT, '100 commands more')
    states = {state.stamp_ns: state for state in states_of(loop.states)}
    laws = []
    for index, message in enumerate(loop.commands.since(0)):
        stamp = message.header.stamp.sec * 10 ** 9 + message.header.stamp.nanosec
        state = states.get(stamp)
        if state is None:
            # A state the probe lost (its queue overflowed on a loaded machine): the command
            # cannot be checked, and no law is claimed for it.
            continue
        force = message.wrench.force.x
        old = force == control_force(state.x1, state.v1, state.fw, gains)
        new = force == control_force(state.x1, state.v1, state.fw, new_gains)
        assert old != new, f'the command stamped {stamp} ns is neither law (or both): {force}'
        laws.append((index, 'new' if new else 'old'))
    order = [law for _, law in laws]
    switch_at = order.index('new')
    switch = laws[switch_at][0]
    # The old gain up to the change, the new one for every state answered after it.
    assert order == ['old'] * switch_at + ['new'] * (len(order) - switch_at)
    assert switch_at >= 50 and len(order) - switch_at >= 50, (switch_at, len(order))
    assert before <= switch <= after, (before, switch, after)


def test_ros2_service_call_resets_the_plant_to_the_initial_state(ros):
    from impact_sim_ros.model.scenario import load_scenario
    from ros_helpers import offline_simulation

    initial = load_scenario(config_file(3)).initial
    loop = start_closed_loop(ros, config_file(3), mode='lockstep')
    ros.wait_until(lambda: len(loop.states) >= 300, TIMEOUT, '300 states')
    paused = ros2_spinning(ros, 'service', 'call', '/plant/pause', 'std_srvs/srv/SetBool',
                           '{data: true}')
    reset = ros2_spinning(ros, 'service', 'call', '/plant/reset', 'std_srvs/srv/Trigger')
    assert reset.returncode == 0, reset.stderr
    assert 'success=True' in reset.stdout, reset.stdout
    at = re.search(r"message='reset to the initial state at t = ([0-9.]+) s'", reset.stdout)
    assert at, reset.stdout
    reset_ns = round(float(at.group(1)) * 1e9)
    # The pending state was sent: the initial state takes the next tick's stamp.
    tick = int(re.search(r'\(tick ([0-9]+)\)', paused.stdout).group(1))
    assert reset_ns == tick_ns(tick + 1), (paused.stdout, reset.stdout)
    resumed = ros2_spinning(ros, 'service', 'call', '/plant/pause', 'std_srvs/srv/SetBool',
                            '{data: false}')
    assert 'running at t = ' in resumed.stdout, resumed.stdout
    ros.wait_until(lambda: last_stamp(loop.states) >= reset_ns + tick_ns(200),
                   TIMEOUT, '200 states after the reset')
    after = [state for state in states_of(loop.states) if state.stamp_ns >= reset_ns]
    assert after[0].stamp_ns == reset_ns
    assert after[0].x == (initial.x1, initial.v1, initial.x2, initial.v2)
    # From there the run is the offline one again, shifted by the reset time.
    sim = offline_simulation(config_file(3), 0.2)
    for k, state in enumerate(after[:201]):
        assert state.stamp_ns == reset_ns + tick_ns(k)
        reference = (sim.x1[k], sim.v1[k], sim.x2[k], sim.v2[k])
        assert max(abs(a - b) for a, b in zip(state.x, reference)) <= 1e-9, (k, state)
