"""
Bad commands to the plant and bad states to the controller, over real DDS (see ros_helpers.py).

The plant rejects and counts every command that is not finite, exceeds ``max_force`` or
carries other wrench components, and its state goes on exactly as with the good commands
alone. The controller ignores every state that breaks the topic contract (no command for it),
warns at most once a second however many come, and keeps answering the good ones. A tick the
plant cannot integrate stops the loop at the last good state, with the reason in its
diagnostics, until the parameters are fixed.
"""

import math
import re
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import COMMAND_TOPIC, DIAGNOSTICS_TOPIC, STATE_TOPIC
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.params import InitialState
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import load_scenario
from impact_sim_ros.ros.messages import command_message, LOOP_QOS, state_message
import pytest
from rclpy.parameter import Parameter
from ros_helpers import (
    commands_of, config_file, diagnostics_of, offline_simulation, start_closed_loop, states_of,
    tick_ns)
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

pytestmark = pytest.mark.ros

RATE = 1000.0
PLANT_STATUS = 'plant: loop'
CONTROLLER_STATUS = 'controller: loop'
ERROR = ord(DiagnosticStatus.ERROR)


def bad_commands(stamp_ns: int, max_force: float):
    """Commands the plant must reject, each stamped ``stamp_ns``."""
    commands = [command_message(stamp_ns, value) for value in (
        math.nan, math.inf, -math.inf, math.nextafter(max_force, math.inf),
        -math.nextafter(max_force, math.inf), 1e300, -10.0 * max_force)]
    for part, axis, value in (('force', 'y', 1.0), ('torque', 'x', 0.5), ('torque', 'z', -1e-3),
                              ('force', 'z', math.nan)):
        message = command_message(stamp_ns, 0.5 * max_force)
        setattr(getattr(message.wrench, part), axis, value)
        commands.append(message)
    return commands


def latest_values(recorder, status_name):
    statuses = diagnostics_of(recorder, status_name)
    return statuses[-1][2] if statuses else {}


def start_plant(ros, mode, *arguments):
    ros.start('plant', ['--ros-args', '--params-file', config_file(3), '-p', f'mode:={mode}',
                        '-p', f'rate_hz:={RATE!r}', '-p', 'min_subscribers:=1',
                        '-p', 'start_paused:=true', *arguments])


def resume(ros):
    response = ros.call(SetBool, '/plant/pause', SetBool.Request(data=False))
    assert response.success, response.message


def test_lockstep_rejects_bad_commands_and_runs_as_with_good_ones_alone(ros):
    duration, max_force = 0.5, 100.0
    scenario = load_scenario(config_file(3))
    states = ros.record(JointState, STATE_TOPIC)
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    publisher = ros.node.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
    sent = {'bad': 0, 'good': 0}

    def answer(message):
        # The probe is the controller: before the law's command, every bad one for that state.
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        for command in bad_commands(stamp, max_force):
            publisher.publish(command)
            sent['bad'] += 1
        force = control_force(message.position[0], message.velocity[0], message.effort[1],
                              scenario.gains)
        publisher.publish(command_message(stamp, force))
        sent['good'] += 1

    ros.node.create_subscription(JointState, STATE_TOPIC, answer, LOOP_QOS)
    start_plant(ros, 'lockstep', '-p', f'max_force:={max_force!r}', '-p',
                f'duration:={duration!r}')
    ros.wait_until(lambda: publisher.get_subscription_count() >= 1, 20.0,
                   'the plant subscribing to the commands')
    ros.wait_until(lambda: states.publisher_count() >= 1, 20.0, 'the plant publishing states')
    started = time.monotonic()
    resume(ros)
    final = tick_ns(int(round(duration * RATE)))
    ros.wait_until(lambda: final in states.stamps(), 60.0,
                   f'the state at {duration} s')
    elapsed = time.monotonic() - started
    ticks = int(round(duration * RATE))

    def counted():
        values = latest_values(diagnostics, PLANT_STATUS)
        # Every bad command rejected; every good one advanced the plant but those answering
        # the final state or a re-sent one (ignored).
        return (int(values.get('rejected_commands', -1)) == sent['bad']
                and int(values.get('ignored_commands', -1)) == sent['good'] - ticks)

    ros.wait_until(counted, 10.0, f'rejected_commands = {sent["bad"]} and ignored_commands = '
                   f'{sent["good"] - ticks} in the diagnostics')
    values = latest_values(diagnostics, PLANT_STATUS)
    assert values['finished'] == 'True' and int(values['ticks']) == ticks

    # The run is the offline one, state by state, as if no bad command had been sent.
    sim = offline_simulation(config_file(3), duration, RATE)
    distinct = {}
    for state in states_of(states):
        assert all(math.isfinite(value) for value in state)
        distinct.setdefault(state.stamp_ns, state)
    assert sorted(distinct) == [tick_ns(k) for k in range(len(sim.t))]
    for k, stamp in enumerate(sorted(distinct)):
        reference = (sim.x1[k], sim.v1[k], sim.x2[k], sim.v2[k])
        error = max(abs(a - b) for a, b in zip(distinct[stamp].x, reference))
        assert error <= 1e-9, f'state {k} differs from the good-commands-only run by {error:g}'
    assert any(state.fw > 0.0 for state in distinct.values()), 'no contact in the run'

    # Thousands of rejections, a throttled handful of warnings (at most one a second).
    ros.stop_all()
    warnings = ros.processes[0].log(last=10 ** 7).count('rejected command')
    assert sent['bad'] >= 5000
    assert 1 <= warnings <= elapsed + 2, f'{warnings} warnings in {elapsed:.1f} s'


def test_realtime_bad_commands_never_replace_the_held_force(ros):
    max_force = 1.5  # the good command is exactly at the limit, which is allowed
    scenario = load_scenario(config_file(3))
    states = ros.record(JointState, STATE_TOPIC)
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    publisher = ros.node.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
    # The one good command answers state 0: max_command_delay keeps it fresh for the test.
    start_plant(ros, 'realtime', '-p', f'max_force:={max_force!r}',
                '-p', 'command_timeout:=1000.0', '-p', 'max_command_delay:=1000.0')
    ros.wait_until(lambda: publisher.get_subscription_count() >= 1, 20.0,
                   'the plant subscribing to the commands')
    ros.wait_until(lambda: states.publisher_count() >= 1, 20.0, 'the plant publishing states')
    resume(ros)
    sent = 0

    def burst(count=5):
        # About 1000 bad commands a second: a flood the plant takes in without dropping any
        # (its reader keeps 1000; a flood ten times denser overflows that, and is not counted).
        nonlocal sent
        for _ in range(count):
            for command in bad_commands(0, max_force):
                publisher.publish(command)
                sent += 1
        ros.spin_for(0.05)

    # Phase 1, no valid command yet: bad ones must not start the loop, which waits at state 0
    # for its first answer.
    ros.wait_until(lambda: len(states) >= 1, 20.0, 'the first state')
    for _ in range(12):
        burst()
    ros.wait_until(lambda: int(latest_values(diagnostics, PLANT_STATUS).get(
        'rejected_commands', -1)) == sent, 10.0, f'rejected_commands = {sent}')
    assert {state.stamp_ns for state in states_of(states)} == {0}, 'the loop started'
    # Phase 2: a valid command at the limit, then more bad ones: it stays the held force.
    publisher.publish(command_message(0, max_force))
    ros.wait_until(lambda: len(states) >= 100, 20.0, '100 states after the command')
    for _ in range(12):
        burst()
    count = len(states)
    ros.wait_until(lambda: len(states) >= count + 300, 20.0, '300 more states')
    ros.wait_until(lambda: int(latest_values(diagnostics, PLANT_STATUS).get(
        'rejected_commands', -1)) == sent, 10.0, f'rejected_commands = {sent}')

    recorded = states_of(states)
    assert all(all(math.isfinite(value) for value in state) for state in recorded)
    forces = []
    for state, following in zip(recorded, recorded[1:]):
        if following.stamp_ns - state.stamp_ns != tick_ns(1):
            continue  # the first state, published again while the loop waited
        tick = round(state.stamp_ns / tick_ns(1))
        matches = [force for force in (0.0, max_force)
                   if max(abs(a - b) for a, b in zip(_step(scenario, state, tick, force),
                                                     following.x)) <= 1e-9]
        assert len(matches) == 1, f'the step from tick {tick} used neither f = 0 nor 1.5 N'
        forces.append(matches[0])
    assert forces == [max_force] * len(forces), 'a bad command replaced the held force'
    assert len(forces) >= 400


def _step(scenario, state, tick, force):
    """Return the state one tick after ``state`` (at ``tick``) with ``force`` held."""
    initial = InitialState(x1=state.x1, v1=state.v1, x2=state.x2, v2=state.v2)
    plant = Plant(scenario.plant, initial, RATE)
    plant.tick = tick
    return plant.step(force)


# -- the controller -------------------------------------------------------------------------

def _bad_states(stamp_ns: int):
    """States that break the topic contract, each stamped ``stamp_ns``."""
    def state(**changes):
        message = state_message(stamp_ns, (-0.05, 0.1, 0.0, 0.0), 0.0)
        for field, value in changes.items():
            setattr(message, field, value)
        return message

    empty = JointState()
    empty.header.stamp = state_message(stamp_ns, (0.0,) * 4, 0.0).header.stamp
    return [
        state(name=['wall', 'manipulator']), state(name=['a', 'b']), state(name=['manipulator']),
        state(name=[]), state(position=[0.1]), state(position=[0.1, 0.2, 0.3]),
        state(velocity=[]), state(effort=[0.0, 0.0, 0.0]), state(position=[math.nan, 0.0]),
        state(velocity=[0.0, math.inf]), state(effort=[-math.nan, math.nan]),
        state(position=[], velocity=[], effort=[]), empty,
    ]


def test_controller_ignores_bad_states_with_a_throttled_warning(ros):
    scenario = load_scenario(config_file(3))
    commands = ros.record(WrenchStamped, COMMAND_TOPIC)
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    publisher = ros.node.create_publisher(JointState, STATE_TOPIC, LOOP_QOS)
    controller = ros.start('controller', ['--ros-args', '--params-file', config_file(3)])
    ros.wait_until(lambda: publisher.get_subscription_count() >= 1, 20.0,
                   'the controller subscribing to the states')
    ros.wait_until(lambda: commands.publisher_count() >= 1, 20.0,
                   'the controller publishing commands')

    good = {}
    bad = 0
    tick = 0
    started = time.monotonic()
    # 1000+ bad states, a good one after every 13: the good ones must all be answered.
    for _ in range(80):
        for message in _bad_states(tick_ns(tick)):
            publisher.publish(message)
            bad += 1
            tick += 1
        x = (-0.1 + 1e-4 * tick, 0.01 * (tick % 7), 0.0, 0.0)
        publisher.publish(state_message(tick_ns(tick), x, 0.0))
        good[tick_ns(tick)] = x
        tick += 1
        ros.spin_for(0.005)
    burst = time.monotonic() - started
    assert bad >= 1000
    last_good = max(good)
    ros.wait_until(lambda: last_good in commands.stamps(), 20.0,
                   'the answer to the last good state')

    def accounted():
        values = latest_values(diagnostics, CONTROLLER_STATUS)
        return sum(int(values.get(name, -10 ** 6)) for name in (
            'commands', 'ignored_states', 'skipped_states')) == bad + len(good)

    # Every state is answered, ignored (it breaks the contract) or skipped (a newer valid one
    # was waiting: the controller answers only the newest).
    ros.wait_until(accounted, 10.0, f'commands + ignored + skipped = {bad + len(good)}')
    values = latest_values(diagnostics, CONTROLLER_STATUS)
    assert int(values['ignored_states']) >= 1
    elapsed = time.monotonic() - started

    # Only good states were answered, each by the law.
    answered = {stamp: force for stamp, force, _ in commands_of(commands)}
    assert set(answered) <= set(good)
    for stamp, force in answered.items():
        x = good[stamp]
        assert force == control_force(x[0], x[1], 0.0, scenario.gains)

    # The controller still answers a good state.
    count = len(commands)
    publisher.publish(state_message(tick_ns(tick), (-0.1, 0.0, 0.0, 0.0), 0.0))
    ros.wait_until(lambda: len(commands) > count, 10.0, 'the answer to a good state')
    assert controller.alive()

    ros.wait_until(lambda: int(latest_values(diagnostics, CONTROLLER_STATUS).get(
        'commands', -1)) == len(answered) + 1, 10.0, f'commands = {len(answered) + 1}')
    ros.stop_all()
    lines = [line for line in controller.log(last=10 ** 7).splitlines()
             if 'ignored state' in line]
    assert 1 <= len(lines) <= elapsed + 2, (
        f'{len(lines)} warnings for {bad} bad states in {elapsed:.1f} s (burst {burst:.1f} s)')
    # The warning names the rule that the state broke.
    assert all(re.search(r'ignored state: (name|position|velocity|effort)', line)
               for line in lines), lines


# -- a tick the plant cannot integrate ----------------------------------------------------

def test_lockstep_stops_at_a_tick_it_cannot_integrate_and_goes_on_after_a_fix(ros):
    # The same in lockstep: the answer to the failing state is not applied, nothing more is
    # published, and a plant parameter change re-sends the pending state, which the controller
    # answers, so the loop goes on from the last good state without a gap.
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    closed = start_closed_loop(ros, config_file(3), mode='lockstep', rate_hz=1000.0,
                               plant_arguments=['-p', 'p:=1e300'])
    status = []

    def failure():
        status[:] = [entry for entry in diagnostics_of(diagnostics, PLANT_STATUS)
                     if entry[0] == ERROR]
        return status

    ros.wait_until(failure, 30.0, 'an ERROR status of the plant')
    stuck = len(closed.states)
    last = states_of(closed.states)[-1]
    assert 'IntegrationError' in status[0][2]['failure']
    ros.spin_for(1.0)  # longer than the re-send period: nothing is re-sent while stopped
    assert len(closed.states) == stuck
    client = ros.parameter_client('/plant')
    result, = ros.set_parameters(client, [Parameter('p', value=0.1)])
    assert result.successful, result.reason
    ros.wait_until(lambda: len(closed.states) >= stuck + 200, 20.0, '200 states after the fix')
    states = states_of(closed.states)
    stamps = sorted({state.stamp_ns for state in states})
    assert stamps == list(range(0, stamps[-1] + 1, 1_000_000)), 'a tick is missing'
    # The failed tick was not applied: the loop went on from the last good state.
    assert [state for state in states if state.stamp_ns == last.stamp_ns][-1] == last
