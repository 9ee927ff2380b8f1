"""
The plant and controller nodes as real processes over real DDS (see ros_helpers.py).

Lockstep runs must reproduce the offline sampled simulation; realtime runs must keep a gapless
state stream locked to wall time; parameters, services and malformed commands are exercised
through the same interfaces ``ros2 param``/``ros2 service``/``ros2 topic`` would use.
"""

import math
import subprocess
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import COMMAND_TOPIC, DIAGNOSTICS_TOPIC, STATE_TOPIC
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.params import ControllerGains, InitialState
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import load_scenario
from impact_sim_ros.ros.messages import command_message, LOOP_QOS
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import (
    check_lockstep_run, commands_of, config_file, diagnostics_of, executable, last_stamp,
    loop_closed, node_environment, offline_simulation, run_lockstep, start_closed_loop,
    states_of, tick_ns)
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

pytestmark = pytest.mark.ros

RATE = 1000.0
PLANT_STATUS = 'plant: loop'
WARN = ord(DiagnosticStatus.WARN)
ERROR = ord(DiagnosticStatus.ERROR)


def _diagnostics(ros):
    return ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)


def _step_offline(scenario, state, tick, force):
    """Return the next state of the plant from ``state`` at ``tick`` with ``force`` held."""
    initial = InitialState(x1=state.x1, v1=state.v1, x2=state.x2, v2=state.v2)
    plant = Plant(scenario.plant, initial, RATE)
    plant.tick = tick
    return plant.step(force)


# -- 1, 2: lockstep against the offline simulation -----------------------------------------


@pytest.fixture(scope='module')
def case3_run():
    """One lockstep run of case 3, shared by the tests that only read it."""
    return {}


@pytest.mark.parametrize('delay', [0, 3])
def test_lockstep_case3_matches_offline_simulation(ros, case3_run, delay):
    # With a delay the plant holds the answer to the state d ticks back: the controller must
    # answer every state, in order.
    duration = 1.5
    loop = run_lockstep(ros, config_file(3), duration,
                        plant_arguments=['-p', f'delay_ticks:={delay}'],
                        controller_arguments=['-p', f'answer_every_state:={bool(delay)}'.lower()])
    states = check_lockstep_run(loop, config_file(3), duration, delay=delay)
    if delay == 0:
        case3_run['states'] = states
    # The run exercised contact: the manipulator reached the wall.
    assert any(state.fw > 0.0 for state in states)


def test_a_controller_that_skips_states_stops_a_delayed_loop_with_a_clear_error(ros):
    # The package's controller answers only the newest state waiting unless
    # answer_every_state is true: with the plant 3 states ahead it skips some, and the answer
    # the plant needs never comes. The plant says so at once instead of waiting for ever.
    diagnostics = _diagnostics(ros)
    loop = start_closed_loop(ros, config_file(3), plant_arguments=['-p', 'delay_ticks:=3'])

    def stopped():
        return [message for level, message, _ in diagnostics_of(diagnostics, PLANT_STATUS)
                if level == ERROR]

    ros.wait_until(stopped, 20.0, 'the plant reporting the skipped state')
    message = stopped()[-1]
    assert 'with delay_ticks = 3 the plant holds the answer to every state' in message
    assert "set the controller's answer_every_state:=true" in message
    assert loop.plant.alive() and loop.controller.alive()
    # The loop stopped: no state follows the last one, re-sent or new.
    count = len(loop.states)
    ros.spin_for(0.7)  # longer than the plant's re-send period
    assert len(loop.states) == count

    # A reset starts the loop again and the count of ticks afresh, f = 0 for the first 3: up
    # to the next skipped state the states are the offline loop of that delay from the start.
    response = ros.call(Trigger, '/plant/reset', Trigger.Request(), idempotent=False)
    assert response.success, response.message
    ros.wait_until(lambda: any(text != message for text in stopped()), 20.0,
                   'the plant reporting a skipped state after the reset')
    after = states_of(loop.states, count)
    assert len(after) >= 4, 'the plant did not step the 3 ticks without an answer'
    sim = offline_simulation(config_file(3), len(after) / RATE, delay=3)
    for j, state in enumerate(after):
        assert state.stamp_ns == after[0].stamp_ns + tick_ns(j)
        # Not bit for bit: the ticks run over later times, rounded differently (as in
        # test_pause_and_reset_in_lockstep).
        np.testing.assert_allclose(state.x, (sim.x1[j], sim.v1[j], sim.x2[j], sim.v2[j]),
                                   rtol=0.0, atol=1e-9, err_msg=f'state {j} after the reset')


def test_lockstep_diagnostics_report_the_wall_time_of_a_step(ros):
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    run_lockstep(ros, config_file(3), 2.0)
    ros.wait_until(lambda: any(values['finished'] == 'True' for _, _, values in
                               diagnostics_of(diagnostics, PLANT_STATUS)), 10.0,
                   'a plant status once finished')
    running = [values for _, _, values in diagnostics_of(diagnostics, PLANT_STATUS)
               if int(values['ticks']) > 0]
    assert running
    last = running[-1]
    # One period per step, state to state: positive and no longer than the run.
    wall = float(last['run_wall_time_s'])
    assert 0.0 < float(last['run_period_p50_s']) <= float(last['run_period_max_s']) <= wall
    assert int(last['run_period_count']) >= int(last['ticks']) - 2
    assert any(float(values['period_p50_s']) > 0.0 for values in running)


def test_the_controller_checks_its_gains_with_the_plants_k1_and_c1(ros):
    # The presets' controller sections name no k1 or c1: the controller takes the plant's.
    start_closed_loop(ros, config_file(3), mode='lockstep', rate_hz=RATE)
    controller = ros.parameter_client('/controller')
    plant = ros.parameter_client('/plant')

    def follows(k1, c1):
        return lambda: (ros.get_parameter(controller, 'k1') == k1
                        and ros.get_parameter(controller, 'c1') == c1)

    ros.wait_until(follows(10.0, 0.2), 10.0, "the controller taking the plant's k1 and c1")
    # k1 + Kp = 5 > 0: condition (13) holds with the plant's k1, so Kp = -5 is accepted.
    result = ros.set_parameter(controller, 'Kp', -5.0)
    assert result.successful, result.reason
    result = ros.set_parameter(controller, 'Kp', -20.0)
    assert not result.successful and '(13)' in result.reason, result.reason
    # A change of the plant's k1 reaches the check.
    assert ros.set_parameter(plant, 'k1', 25.0).successful
    ros.wait_until(follows(25.0, 0.2), 10.0, "the controller following the plant's new k1")
    assert ros.set_parameter(controller, 'Kp', -20.0).successful
    # One the gains cannot stand with is refused with the reason, and the old value kept.
    assert ros.set_parameter(plant, 'k1', 1.0).successful
    ros.spin_for(1.0)
    assert ros.get_parameter(controller, 'k1') == 25.0


def test_a_rejected_call_leaves_the_declared_types_in_the_descriptors(ros):
    # rclpy writes Kv's new type into its descriptor, then rejects the whole call for the
    # read-only realtime_priority before any on-set callback runs.
    start_closed_loop(ros, config_file(3), mode='lockstep', rate_hz=RATE)
    controller = ros.parameter_client('/controller')
    results = ros.set_parameters(controller, [Parameter('Kv', value=5),
                                              Parameter('realtime_priority', value=3)],
                                 atomic=True)
    assert not results[0].successful
    described = ros.wait_future(controller.describe_parameters(['Kv']), 10.0,
                                'describe_parameters Kv').descriptors[0]
    assert described.type == Parameter.Type.DOUBLE.value, described
    assert ros.get_parameter(controller, 'Kv') == 3.0


def test_lockstep_case5_pushing_matches_offline_simulation(ros):
    duration = 1.0
    loop = run_lockstep(ros, config_file(5), duration)
    states = check_lockstep_run(loop, config_file(5), duration)
    assert states[-1].fw > 0.0 and states[-1].x1 > states[-1].x2


def test_lockstep_is_deterministic(ros, case3_run):
    duration = 1.5
    if 'states' not in case3_run:
        first = states_of(run_lockstep(ros, config_file(3), duration).states)
        ros.stop_all()
    else:
        first = case3_run['states']
    second = states_of(run_lockstep(ros, config_file(3), duration).states)
    assert len(first) == len(second) == int(duration * RATE) + 1
    differing = [k for k, (a, b) in enumerate(zip(first, second)) if a != b]
    assert not differing, f'{len(differing)} states differ, first at tick {differing[0]}'


# -- 3: realtime ----------------------------------------------------------------------------


def test_realtime_stream_is_gapless_and_keeps_up_or_says_it_cannot(ros):
    diagnostics = ros.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
    loop = start_closed_loop(ros, config_file(3), mode='realtime', rate_hz=RATE)
    ros.wait_until(lambda: len(loop.states) > 0, 10.0, 'the first state')
    first = loop.states.messages[0]
    ros.wait_until(lambda: loop.states.messages[-1].arrival - first.arrival >= 2.0
                   and len(loop.commands) > 0, 20.0, '2 s of states and a command')
    mark = len(diagnostics)
    ros.wait_until(lambda: diagnostics_of(diagnostics, PLANT_STATUS, mark), 5.0,
                   'a plant status after 2 s of states')
    states = states_of(loop.states)
    stamps = [state.stamp_ns for state in states]
    steps = [b - a for a, b in zip(stamps, stamps[1:])]
    bad = [(k, step) for k, step in enumerate(steps) if step != tick_ns(1)]
    assert not bad, f'{len(bad)} gaps or repeats in {len(stamps)} states, first {bad[:5]}'
    assert all(all(math.isfinite(value) for value in state) for state in states)
    # The plant's own account (the probe's arrival times lag on a loaded machine): its
    # simulation time keeps up with the wall time of its ticks, or it says how far behind it
    # is, as a WARN status.
    level, message, values = diagnostics_of(diagnostics, PLANT_STATUS, mark)[-1]
    sim, wall = float(values['sim_time_s']), float(values['run_wall_time_s'])
    behind = float(values['behind_s'])
    if abs(sim - wall) > 0.1 * wall + 0.01:
        assert behind > 0.05 and level == WARN and 'behind the wall clock' in message, (
            f'{sim:.3f} s of simulation time in {wall:.3f} s of wall time, reported: '
            f'{message!r}, behind_s = {behind}')
    # The controller closed the loop: it answered states from the first one on (the plant
    # waits for that answer), the newest of those waiting each time.
    answered = commands_of(loop.commands)
    assert answered and answered[0][0] == 0
    assert len(answered) >= 0.2 * len(states)
    assert int(values['window_fresh_ticks']) > 0


# -- 4: parameters at run time --------------------------------------------------------------


def test_parameters_at_run_time(ros):
    loop = start_closed_loop(ros, config_file(3), mode='lockstep', rate_hz=RATE)
    controller = ros.parameter_client('/controller')
    plant = ros.parameter_client('/plant')
    ros.wait_until(lambda: len(loop.commands) >= 100, 20.0, '100 commands')

    # A valid gain change applies to the commands that follow it.
    old = ControllerGains(Kp=15.0, Kv=3.0, Kf=0.0, xd=0.0)
    new = ControllerGains(Kp=20.0, Kv=3.0, Kf=0.0, xd=0.0)
    before = len(loop.commands)
    result = ros.set_parameter(controller, 'Kp', 20.0)
    answered_ns = time.time_ns()
    assert result.successful, result.reason
    # Counted in DDS's reception times (system clock), not in what the probe had taken: on a
    # loaded machine its Python lags DDS, and commands received before the response wait.
    ros.wait_until(lambda: sum(1 for entry in loop.commands.messages[before:]
                               if entry.received_ns > answered_ns) >= 200, 20.0,
                   '200 commands after the change')
    # The probe's two subscriptions are taken independently: wait until every state that
    # a recorded command answers has arrived too. One snapshot of the commands: more keep
    # coming meanwhile, and their states may not have arrived yet.
    entries = loop.commands.messages[before:]
    after_response = before + sum(1 for entry in entries if entry.received_ns <= answered_ns)
    commands = commands_of(loop.commands, before)[:len(entries)]
    answered = {stamp for stamp, _, _ in commands}
    ros.wait_until(lambda: answered <= loop.states.stamps(),
                   20.0, 'the states of the recorded commands')
    by_stamp = {state.stamp_ns: state for state in states_of(loop.states)}
    laws = []
    for stamp, force, _ in commands:
        state = by_stamp[stamp]
        f_old = control_force(state.x1, state.v1, state.fw, old)
        f_new = control_force(state.x1, state.v1, state.fw, new)
        if abs(f_old - f_new) < 1e-9:
            continue  # both laws agree here: says nothing
        if force == f_old:
            laws.append('old')
        elif force == f_new:
            laws.append('new')
        else:
            raise AssertionError(f'command {stamp} ns: {force!r} follows neither Kp = 15 '
                                 f'({f_old!r}) nor Kp = 20 ({f_new!r})')
    switch = laws.index('new') if 'new' in laws else len(laws)
    assert laws[switch:] == ['new'] * (len(laws) - switch), 'a command went back to Kp = 15'
    assert len(laws) - switch >= 150, f'only {len(laws) - switch} commands with Kp = 20'
    # The change took effect promptly: within 0.2 s of commands after the response.
    assert switch <= after_response - before + int(0.2 * RATE)
    assert ros.get_parameter(controller, 'Kp') == 20.0

    # Rejected updates: the reason names the parameter or the rule; nothing changes.
    rejected = [
        (controller, 'Kp', math.nan, Parameter.Type.DOUBLE, ('Kp', 'finite')),
        (controller, 'Kp', 'text', None, ('type',)),
        (controller, 'Kv', -100.0, None, ('Kv', '(15)', 'allow_unstable')),
        (plant, 'm1', -1.0, None, ('m1',)),
        (plant, 'rate_hz', 500.0, None, ('rate_hz', 'read-only')),
    ]
    for client, name, value, type_, words in rejected:
        unchanged = ros.get_parameter(client, name)
        result = ros.set_parameter(client, name, value, type_)
        assert not result.successful, f'{client.remote_node_name} {name} = {value!r} accepted'
        for word in words:
            assert word in result.reason, (
                f'{name} = {value!r}: the reason {result.reason!r} does not name {word!r}')
        assert ros.get_parameter(client, name) == unchanged
    ros.check_processes()
    assert ros.get_parameter(controller, 'Kv') == 3.0
    assert ros.get_parameter(plant, 'm1') == 1.0

    # A valid plant parameter is accepted and the loop keeps running.
    result = ros.set_parameter(plant, 'p', 0.2)
    assert result.successful, result.reason
    assert ros.get_parameter(plant, 'p') == 0.2
    count = len(loop.states)
    ros.wait_until(lambda: len(loop.states) >= count + 100, 20.0, 'states after setting p')
    ros.check_processes()


# -- 5: a controller that stops -------------------------------------------------------------


def test_plant_holds_zero_force_when_the_controller_stops(ros):
    scenario = load_scenario(config_file(3))
    diagnostics = _diagnostics(ros)
    # xd != 0: the law's force stays clearly non-zero, so f = 0 is told apart from it.
    loop = start_closed_loop(ros, config_file(3), mode='realtime', rate_hz=RATE,
                             plant_arguments=['-p', 'command_timeout:=0.05'],
                             controller_arguments=['-p', 'xd:=-0.05'])

    def plant_status(start=0):
        return diagnostics_of(diagnostics, PLANT_STATUS, start)

    ros.wait_until(lambda: any(loop_closed(*status) for status in plant_status()), 15.0,
                   'a plant status while running with commands arriving')
    assert len(commands_of(loop.commands)) > 0
    mark = len(diagnostics)
    loop.controller.stop()

    def warned():
        return [status for status in plant_status(mark)
                if status[0] == WARN and 'holding f = 0' in status[1]]

    ros.wait_until(lambda: len(warned()) >= 2, 10.0, 'two WARN plant statuses')
    first, second = warned()[:2]
    assert int(second[2]['stale_commands']) > int(first[2]['stale_commands']) > 0
    assert float(first[2]['command_silence_s']) > 0.05

    # Every step after the first WARN report used f = 0.
    since = float(first[2]['sim_time_s'])
    states = [state for state in states_of(loop.states) if state.stamp_ns / 1e9 > since]
    assert len(states) >= 200
    gains = ControllerGains(Kp=15.0, Kv=3.0, Kf=0.0, xd=-0.05)
    checked = distinguishable = 0
    for state, following in zip(states, states[1:]):
        if following.stamp_ns - state.stamp_ns != tick_ns(1):
            continue
        tick = round(state.stamp_ns / tick_ns(1))
        predicted = _step_offline(scenario, state, tick, 0.0)
        error = max(abs(a - b) for a, b in zip(predicted, following.x))
        assert error <= 1e-8, f'the step from {state.stamp_ns} ns did not use f = 0 ({error})'
        checked += 1
        # Would the law's force have been visible in this step?
        law = control_force(state.x1, state.v1, state.fw, gains)
        with_law = _step_offline(scenario, state, tick, law)
        if max(abs(a - b) for a, b in zip(with_law, following.x)) > 1e-6:
            distinguishable += 1
    assert checked >= 200
    assert distinguishable >= 100, f'f = 0 was told apart from the law in {distinguishable}'


# -- 6: invalid start-up values -------------------------------------------------------------


def test_invalid_start_up_values_exit_with_one_clear_line():
    cases = [
        ('plant', ['-p', 'm1:=-1.0'], ('m1',)),
        ('plant', ['-p', 'm1:=1'], ('m1', 'float')),
        # The default mode is realtime, whose delay is measured, not set.
        ('plant', ['-p', 'delay_ticks:=2'], ('delay_ticks = 2 needs mode lockstep',)),
        ('controller', ['-p', 'Kv:=-10.0'], ('(15)', 'Kv', 'allow_unstable')),
    ]
    env = node_environment()
    processes = [subprocess.Popen([executable(name), '--ros-args', *arguments], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for name, arguments, _ in cases]
    try:
        outputs = [process.communicate(timeout=30) for process in processes]
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()
    for (name, arguments, words), process, (_, stderr) in zip(cases, processes, outputs):
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert process.returncode not in (0, None), f'{name} {arguments} started'
        assert len(lines) == 1, f'{name} {arguments}: stderr is {stderr!r}'
        assert lines[0].startswith(f'{name}: error: ')
        assert 'Traceback' not in stderr
        for word in words:
            assert word in lines[0], f'{name} {arguments}: {lines[0]!r} does not name {word!r}'


# -- 7: services ----------------------------------------------------------------------------


def test_pause_and_reset_in_lockstep(ros):
    scenario = load_scenario(config_file(3))
    loop = start_closed_loop(ros, config_file(3), mode='lockstep', rate_hz=RATE)
    ros.wait_until(lambda: len(loop.states) >= 300, 20.0, '300 states')

    # Pause: the stream stops (allowing for the messages in flight), resume: it goes on.
    response = ros.call(SetBool, '/plant/pause', SetBool.Request(data=True))
    assert response.success and response.message.startswith('paused at t = ')
    ros.spin_for(0.2)
    paused_count = len(loop.states)
    paused_at = last_stamp(loop.states)
    ros.spin_for(0.7)  # longer than the plant's re-send period: it must not re-send either
    assert len(loop.states) == paused_count, 'states published while paused'
    response = ros.call(SetBool, '/plant/pause', SetBool.Request(data=False))
    assert response.success and response.message.startswith('running at t = ')
    ros.wait_until(lambda: len(loop.states) >= paused_count + 200, 20.0, 'states after resume')
    resumed = states_of(loop.states, paused_count)
    assert resumed[0].stamp_ns in (paused_at, paused_at + tick_ns(1))

    # Reset: back to the initial state, time going on.
    count = len(loop.states)
    response = ros.call(Trigger, '/plant/reset', Trigger.Request(), idempotent=False)
    assert response.success, response.message
    initial = (scenario.initial.x1, scenario.initial.v1, scenario.initial.x2,
               scenario.initial.v2)
    ros.wait_until(lambda: any(state.x == initial for state in states_of(loop.states, count)),
                   10.0, 'the initial state after reset')
    ros.wait_until(lambda: len(loop.states) >= count + 300, 20.0, 'states after reset')
    ros.stop_all()

    states = states_of(loop.states)
    reset_index = next(k for k in range(count, len(states)) if states[k].x == initial)
    reset_stamp = states[reset_index].stamp_ns
    # Time goes on: the initial state takes the tick after the state pending at the reset.
    assert reset_stamp == states[reset_index - 1].stamp_ns + tick_ns(1) > paused_at

    # Distinct states are gapless; a stamp seen twice is the same state, sent again (at resume).
    first_of = {}
    for k, state in enumerate(states):
        if state.stamp_ns in first_of:
            assert state == states[first_of[state.stamp_ns]], (
                f'two different states stamped {state.stamp_ns} ns')
        first_of.setdefault(state.stamp_ns, k)
    distinct = sorted(first_of)
    assert distinct == [tick_ns(k) for k in range(len(distinct))], 'a tick is missing'

    # Pausing and resuming changed nothing: up to the reset the run is the offline one...
    before_reset = [states[first_of[stamp]] for stamp in distinct if stamp < reset_stamp]
    ticks_after = round((distinct[-1] - reset_stamp) / tick_ns(1))
    sim = offline_simulation(config_file(3), max(len(before_reset), ticks_after + 1) / RATE)
    for k, state in enumerate(before_reset):
        reference = (sim.x1[k], sim.v1[k], sim.x2[k], sim.v2[k])
        assert max(abs(a - b) for a, b in zip(state.x, reference)) <= 1e-9, (
            f'state {k} before the reset differs from the offline simulation')
    # ...and after the reset it is the offline run again, shifted by the reset time.
    after_reset = [states[k] for k in range(reset_index, len(states))
                   if states[k].stamp_ns >= reset_stamp]
    seen = set()
    for state in after_reset:
        if state.stamp_ns in seen:
            continue
        seen.add(state.stamp_ns)
        j = round((state.stamp_ns - reset_stamp) / tick_ns(1))
        reference = (sim.x1[j], sim.v1[j], sim.x2[j], sim.v2[j])
        error = max(abs(a - b) for a, b in zip(state.x, reference))
        assert error <= 1e-9, (
            f'{j} ticks after the reset the state differs from the offline run by {error:g}: '
            f'{state.x} vs {reference}')


# -- 8: malformed commands ------------------------------------------------------------------


def test_malformed_commands_are_rejected_in_lockstep(ros):
    scenario = load_scenario(config_file(3))
    states = ros.record(JointState, STATE_TOPIC)
    diagnostics = _diagnostics(ros)
    publisher = ros.node.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
    ros.start('plant', ['--ros-args', '--params-file', config_file(3), '-p', 'mode:=lockstep',
                        '-p', 'max_force:=100.0', '-p', 'min_subscribers:=1'])
    ros.wait_until(lambda: publisher.get_subscription_count() >= 1, 20.0,
                   'the plant subscribing to the commands')
    ros.wait_until(lambda: len(states) >= 1, 20.0, 'the first state')
    assert last_stamp(states) == 0

    bad = []
    nan = command_message(0, math.nan)
    bad.append(nan)
    bad.append(command_message(0, 1000.0))
    torque = command_message(0, 1.0)
    torque.wrench.torque.x = 0.5
    bad.append(torque)
    for message in bad:
        publisher.publish(message)
    publisher.publish(command_message(tick_ns(7), 1.0))  # answers no pending state

    def counters():
        for _, _, values in reversed(diagnostics_of(diagnostics, PLANT_STATUS)):
            return values
        return None

    ros.wait_until(lambda: (counters() or {}).get('rejected_commands') == '3'
                   and (counters() or {}).get('ignored_commands') == '1', 10.0,
                   'rejected_commands = 3 and ignored_commands = 1 in the diagnostics')
    values = counters()
    assert values['ticks'] == '0' and float(values['sim_time_s']) == 0.0
    recorded = states_of(states)
    assert all(state.stamp_ns == 0 for state in recorded), 'the state advanced'
    assert all(all(math.isfinite(value) for value in state) for state in recorded)
    initial = scenario.initial.as_tuple()
    assert all(state.x == initial for state in recorded)

    # The plant is still in business: a valid answer advances it by exactly one tick.
    count = len(states)
    publisher.publish(command_message(0, 1.5))
    ros.wait_until(lambda: any(state.stamp_ns == tick_ns(1)
                               for state in states_of(states, count)), 10.0, 'state 1')
    advanced = next(state for state in states_of(states, count)
                    if state.stamp_ns == tick_ns(1))
    expected = Plant(scenario.plant, scenario.initial, RATE).step(1.5)
    assert max(abs(a - b) for a, b in zip(advanced.x, expected)) <= 1e-12
