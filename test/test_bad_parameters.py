"""
Random parameter updates through the nodes' real parameter services (rcl_interfaces).

One realtime closed loop (plant and controller processes, 200 Hz) serves the whole module.
Hypothesis sends updates of the wrong type, NaN, inf, huge, tiny, negative and zero values,
unknown names and several parameters at once (one set_parameters call, or atomically). An
independent model of the rules (``violations``) says what each update must do; the test checks:

- the nodes stay up and the loop keeps going (states and commands flow after each example);
- a rejected update changes nothing (read back with get_parameters, type included) and its
  reason names a parameter it concerns and the rule it broke;
- an accepted one takes effect (read back; for a gain, every command after the switch follows
  the new law (3), computed here from the state it answers).

Types (what ROS does): the nodes declare their parameters with dynamic typing so that a wrong
type reaches their own check, which names the parameter; the type stays fixed all the same, so
an integer for a double parameter is refused ("Kp must be of type float, got integer").
"""

import math
import sys
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from hypothesis import example, given, HealthCheck, settings, strategies as st
from impact_sim_ros.contract import DIAGNOSTICS_TOPIC
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.integrate.integrator import body_rate
from impact_sim_ros.model.params import ControllerGains
from impact_sim_ros.ros import controller_node, plant_parameters
import pytest
from rclpy.parameter import Parameter
from ros_helpers import (
    commands_of, config_file, diagnostics_of, Harness, start_closed_loop, states_of)
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

RATE = 200.0
NODES = {'/plant': plant_parameters.SPECS, '/controller': controller_node.SPECS}
GAIN_NAMES = ('Kp', 'Kv', 'Kf', 'xd')
PLANT_PHYSICS = {spec.name for spec in plant_parameters.PHYSICS}
PLANT_STATUS = 'plant: loop'
ERROR = ord(DiagnosticStatus.ERROR)
UNKNOWN_NAMES = ('bogus', 'M1', 'kp', 'rate', 'x1', 'Kp_', 'plant.m1')
# Values that break (or test) a rule somewhere, besides the random ones.
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e300, -1e300,
                  sys.float_info.max, 5e-324, 1e-300, 1e-12, 1e12, 20.0)


class Loop(NamedTuple):
    harness: Harness
    closed: object  # ros_helpers.ClosedLoop
    clients: Dict[str, object]
    diagnostics: object


@pytest.fixture(scope='module')
def loop(ros_context, tmp_path_factory):
    harness = Harness(str(tmp_path_factory.mktemp('bad_parameters')))
    try:
        diagnostics = harness.record(DiagnosticArray, DIAGNOSTICS_TOPIC, 50)
        closed = start_closed_loop(harness, config_file(3), mode='realtime', rate_hz=RATE)
        clients = {name: harness.parameter_client(name) for name in NODES}
        for name, client in clients.items():
            # The first exchange matches the response writers (no reply is lost after it).
            harness.get_parameters(client, list(NODES[name]))
        harness.wait_until(lambda: len(closed.commands) >= 20, 20.0, '20 commands')
        yield Loop(harness, closed, clients, diagnostics)
    finally:
        harness.close()


# -- the model of the rules -------------------------------------------------------------------

# The double parameters with a FloatingPointRange [0, max], which rclpy checks first.
_RANGED = {node: {name for name, spec in specs.items()
                  if spec.rule in ('> 0', '>= 0') and isinstance(spec.default, float)}
           for node, specs in NODES.items()}
_RULE_WORDS = {'> 0': '> 0', '>= 0': '>= 0', 'finite': 'finite'}


class Violation(NamedTuple):
    names: Tuple[str, ...]  # the parameters a reason may name
    words: Tuple[str, ...]  # any of these names the rule


def _type_of(value) -> Parameter.Type:
    return Parameter(name='x', value=value).type_


def parameter_violation(node: str, name: str, value) -> Optional[Violation]:
    """Return what is wrong with ``value`` for ``name`` on its own, or None."""
    specs = NODES[node]
    if name not in specs:
        # rclpy does not name it (see test_an_unknown_name_is_named_in_the_reason).
        return Violation((), ('undeclared parameter',))
    spec = specs[name]
    if spec.read_only:
        return Violation((name,), ('read-only',))
    if value is None:
        return Violation((name,), ('undeclared',))
    if _type_of(value) != _type_of(spec.default):
        return Violation((name,), ('type',))
    if isinstance(value, float):
        if name in _RANGED[node] and not 0.0 <= value <= sys.float_info.max:
            return Violation((name,), ('out of range', _RULE_WORDS[spec.rule]))
        if spec.rule is None:  # the controller's k1, c1: NaN (unknown) or >= 0
            if not (math.isnan(value) or (math.isfinite(value) and value >= 0.0)):
                return Violation((name,), ('>= 0',))
            return None
        if not math.isfinite(value):
            return Violation((name,), ('finite',))
        if spec.rule == '> 0' and not value > 0.0:
            return Violation((name,), ('> 0',))
        if spec.rule == '>= 0' and not value >= 0.0:
            return Violation((name,), ('>= 0',))
    return None


def whole_violation(node: str, values: Dict[str, object]) -> Optional[Violation]:
    """Return what is wrong with the node's values taken together, or None."""
    if node == '/plant':
        limit = plant_parameters.MAX_FREE_STEPS_PER_TICK * 0.5 * values['rate_hz']
        for names in (('m1', 'k1', 'c1'), ('m2', 'k2', 'c2')):
            m, k, c = (values[name] for name in names)
            if body_rate(1.0 / m, k, c) > limit:
                return Violation(names, ('rate',))
        return None
    if values['allow_unstable']:
        return None
    k1 = 0.0 if math.isnan(values['k1']) else values['k1']
    c1 = 0.0 if math.isnan(values['c1']) else values['c1']
    if not k1 + values['Kp'] > 0.0:
        return Violation(('Kp', 'k1'), ('(13)',))
    if not c1 + values['Kv'] >= 0.0:
        return Violation(('Kv', 'c1'), ('(15)',))
    if not values['Kf'] >= 0.0:
        return Violation(('Kf',), ('(18)',))
    return None


def expected_results(node: str, values: Dict[str, object], updates, atomic: bool):
    """Return [(accepted, violations)] per result and the node's values afterwards."""
    values = dict(values)
    if atomic:
        found = [v for v in (parameter_violation(node, n, x) for n, x in updates) if v]
        if not found:
            changed = {**values, **dict(updates)}
            whole = whole_violation(node, changed)
            if whole is None:
                return [(True, [])], changed
            found = [whole]
        return [(False, found)], values
    results = []
    for name, value in updates:
        violation = parameter_violation(node, name, value)
        if violation is None:
            violation = whole_violation(node, {**values, name: value})
        if violation is None:
            values[name] = value
            results.append((True, []))
        else:
            results.append((False, [violation]))
    return results, values


# -- the strategies ---------------------------------------------------------------------------

parameter_values = st.one_of(
    st.sampled_from(SPECIAL_FLOATS),
    st.floats(-100.0, 100.0),
    st.floats(allow_nan=False),
    st.integers(-10 ** 6, 10 ** 6),
    st.booleans(),
    st.text(max_size=6),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=3),
    st.just(None),  # NOT_SET: an attempt to undeclare
)


@st.composite
def update_sets(draw):
    node = draw(st.sampled_from(sorted(NODES)))
    names = st.one_of(st.sampled_from(sorted(NODES[node])), st.sampled_from(UNKNOWN_NAMES))
    updates = draw(st.lists(st.tuples(names, parameter_values), min_size=1, max_size=3))
    return node, updates, draw(st.booleans())


# -- reading and checking ---------------------------------------------------------------------

def read_all(loop: Loop, node: str) -> Dict[str, object]:
    """Return the node's parameter values; their types and descriptors' must be the declared."""
    names = sorted(NODES[node])
    client = loop.clients[node]
    read = loop.harness.get_parameters(client, names)
    described = loop.harness.wait_future(client.describe_parameters(names), 10.0,
                                         f'describe_parameters on {node}').descriptors
    for (name, (type_, _)), descriptor in zip(sorted(read.items()), described):
        declared = _type_of(NODES[node][name].default)
        assert type_ == declared, f'{node} {name} is now of type {type_}'
        # A rejected update of another type must not leave that type in the descriptor.
        assert descriptor.type == declared.value, f'{node} {name} is described as {descriptor}'
    return {name: value for name, (_, value) in read.items()}


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def assert_values(actual: Dict[str, object], expected: Dict[str, object], what: str) -> None:
    wrong = {name: (actual[name], expected[name]) for name in expected
             if not same(actual[name], expected[name])}
    assert not wrong, f'{what}: read back (got, expected) {wrong}'


def assert_reason(reason: str, violations: List[Violation], what: str) -> None:
    for violation in violations:
        named = not violation.names or any(name in reason for name in violation.names)
        if named and any(word in reason for word in violation.words):
            return
    assert False, f'{what}: the reason {reason!r} names none of {violations}'


def assert_law_switch(loop: Loop, start: int, answered_ns: int, old: ControllerGains,
                      new: ControllerGains) -> None:
    """Every command after some switch, within 0.2 s of the response, follows the new gains."""
    harness, closed = loop.harness, loop.closed
    # Counted in DDS's reception times of the commands (``answered_ns``: when the response
    # came), not in what the probe had taken: on a loaded machine its Python lags DDS, and the
    # commands received before the response could fill the 100 awaited (CI: one new command).
    # Enough commands that some are in contact, where a change of Kf shows (a realtime
    # controller answers the newest state, not every one).
    harness.wait_until(
        lambda: sum(1 for entry in closed.commands.messages[start:]
                    if entry.received_ns > answered_ns) >= 100,
        20.0, '100 commands after the change')
    # One snapshot: commands keep coming while the states are waited for, and a command may
    # reach the probe before the state it answers (two streams; once in CI, 3.34 s).
    entries = closed.commands.messages[start:]
    at_response = sum(1 for entry in entries if entry.received_ns <= answered_ns)
    commands = commands_of(closed.commands, start)[:len(entries)]
    answered = {stamp for stamp, _, _ in commands}
    harness.wait_until(
        lambda: answered <= closed.states.stamps(),
        20.0, 'the states of the recorded commands')
    by_stamp = {state.stamp_ns: state for state in states_of(closed.states)}
    laws = []
    for stamp, force, _ in commands:
        state = by_stamp[stamp]
        f_old = control_force(state.x1, state.v1, state.fw, old)
        f_new = control_force(state.x1, state.v1, state.fw, new)
        if same(f_old, f_new):
            continue  # both laws agree here: says nothing
        assert same(force, f_old) or same(force, f_new), (
            f'command {stamp} ns: {force!r} follows neither {old} nor {new}')
        laws.append('new' if same(force, f_new) else 'old')
    if not laws:
        return  # the change does not show in these states (e.g. Kf while out of contact)
    switch = laws.index('new') if 'new' in laws else len(laws)
    assert laws[switch:] == ['new'] * (len(laws) - switch), 'a command went back to the old law'
    assert len(laws) - switch >= 5, f'only {len(laws) - switch} commands with {new}'
    assert switch <= at_response + int(0.2 * RATE)


def assert_loop_alive(loop: Loop, what: str) -> None:
    harness, closed = loop.harness, loop.closed
    states, commands = len(closed.states), len(closed.commands)
    harness.wait_until(lambda: len(closed.states) >= states + 5
                       and len(closed.commands) >= commands + 5, 20.0,
                       f'states and commands flowing after {what}')
    for process in (closed.plant, closed.controller):
        assert process.alive(), process.describe()


def restore(loop: Loop, node: str, original: Dict[str, object], now: Dict[str, object]) -> None:
    """Set the changed parameters back (atomically); reset the plant after a plant change."""
    changed = [Parameter(name, value=original[name]) for name in original
               if not same(original[name], now[name])]
    if changed:
        results = loop.harness.set_parameters(loop.clients[node], changed, atomic=True)
        assert results[0].successful, f'restoring {changed}: {results[0].reason}'
        if node == '/plant':
            response = loop.harness.call(Trigger, '/plant/reset', Trigger.Request(),
                                         idempotent=False)
            assert response.success, response.message
    assert_values(read_all(loop, node), original, 'after restoring')


# -- the property -----------------------------------------------------------------------------

@settings(max_examples=50, deadline=None, derandomize=False,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(update_sets())
@example(('/plant', [('m1', math.nan)], False))
@example(('/plant', [('H', -1.0)], False))
@example(('/plant', [('p', 0.0)], False))
@example(('/plant', [('m1', 0.0)], False))
@example(('/plant', [('m1', 1e-300)], False))  # a free flight too fast for the tick
@example(('/plant', [('k2', 1e300), ('c2', 1.0)], True))
@example(('/plant', [('rate_hz', 500.0)], False))
@example(('/plant', [('duration', 0.5), ('x1_0', -0.05), ('max_force', -1.0)], False))
@example(('/plant', [('command_timeout', 'text')], False))
@example(('/controller', [('Kp', 20)], False))  # an integer for a double
@example(('/controller', [('Kp', 20.0), ('Kv', -100.0)], True))  # (15): none applied
@example(('/controller', [('Kp', 20.0), ('Kv', -100.0)], False))  # Kp applied, Kv not
@example(('/controller', [('allow_unstable', True), ('Kf', -1.0)], True))
@example(('/controller', [('k1', -1.0), ('c1', math.nan), ('bogus', 1.0)], False))
@example(('/controller', [('xd', None)], False))
def test_random_parameter_updates(loop, update_set):
    node, updates, atomic = update_set
    harness, client = loop.harness, loop.clients[node]
    what = f'{node} {"atomically " if atomic else ""}{updates}'
    original = read_all(loop, node)
    expected, after = expected_results(node, original, updates, atomic)
    start = len(loop.closed.commands)
    results = harness.set_parameters(
        client, [Parameter(name, value=value) for name, value in updates], atomic)
    answered_ns = time.time_ns()
    for result, (accepted, violations) in zip(results, expected):
        assert result.successful == accepted, (
            f'{what}: {"accepted" if result.successful else "rejected"}, expected '
            f'{"accepted" if accepted else "rejected"} ({violations}); reason {result.reason!r}')
        if not accepted:
            assert_reason(result.reason, violations, what)
    now = read_all(loop, node)
    assert_values(now, after, what)

    if node == '/controller' and any(not same(original[g], after[g]) for g in GAIN_NAMES):
        old = ControllerGains(**{g: original[g] for g in GAIN_NAMES})
        new = ControllerGains(**{g: after[g] for g in GAIN_NAMES})
        assert_law_switch(loop, start, answered_ns, old, new)
    if node == '/plant' and any(not same(original[n], after[n]) for n in after):
        # The plant goes on with the new values, or (duration reached, a tick it cannot
        # integrate) stops and says so in its diagnostics.
        mark = len(loop.diagnostics)
        states = len(loop.closed.states)

        def going_on_or_reported():
            if len(loop.closed.states) >= states + 3:
                return True
            return any(level == ERROR or values.get('finished') == 'True'
                       for level, _, values in diagnostics_of(loop.diagnostics, PLANT_STATUS,
                                                              mark))

        harness.wait_until(going_on_or_reported, 10.0, f'{what}: states or a reported stop')
    restore(loop, node, original, now)
    assert_loop_alive(loop, what)


def test_a_value_the_integrator_cannot_handle_stops_the_plant_with_a_reason(loop):
    # p = 1e300 is a valid energy-loss parameter (>= 0), but no contact step is small enough
    # for it: the plant must stop at its last good state and say why, not die or hang.
    harness, closed, client = loop.harness, loop.closed, loop.clients['/plant']
    original = read_all(loop, '/plant')
    results = harness.set_parameters(client, [Parameter('p', value=1e300)])
    assert results[0].successful, results[0].reason
    mark = len(loop.diagnostics)
    response = harness.call(Trigger, '/plant/reset', Trigger.Request(), idempotent=False)
    assert response.success

    def failure():
        for level, message, values in diagnostics_of(loop.diagnostics, PLANT_STATUS, mark):
            if level == ERROR:
                return message, values
        return None

    message, values = harness.wait_until(failure, 20.0, 'an ERROR status of the plant')
    assert 'IntegrationError' in values['failure'] and 'stopped' in message
    stopped_at = float(values['sim_time_s'])
    count = len(closed.states)
    harness.spin_for(0.3)
    assert len(closed.states) == count, 'states published after the failure'
    assert all(math.isfinite(value) for state in states_of(closed.states) for value in state)
    assert closed.plant.alive()
    # The services still answer, and restoring p lets the loop go on.
    assert_values(read_all(loop, '/plant'), {**original, 'p': 1e300}, 'after the failure')
    restore(loop, '/plant', original, {**original, 'p': 1e300})
    assert_loop_alive(loop, 'restoring p')
    assert max(state.stamp_ns for state in states_of(closed.states)) / 1e9 > stopped_at


@pytest.mark.xfail(strict=True, reason=(
    'rclpy (Jazzy) Node._check_undeclared_parameters tests any() on a generator and then '
    'lists what is left of it: the first undeclared name is consumed, so one unknown name '
    "gives the reason 'Invalid access to undeclared parameter(s): []'"))
def test_an_unknown_name_is_named_in_the_reason(loop):
    result, = loop.harness.set_parameters(loop.clients['/plant'],
                                          [Parameter('bogus', value=1.0)])
    assert not result.successful
    assert 'bogus' in result.reason, result.reason
