"""
The controller node: one command for the newest plant state, by the paper's law (3).

f = -Kp (x1 - xd) - Kv x1' - Kf fw x1', computed only from the state message it answers (fw
comes with the state) and stamped with that state's stamp. A thread of its own waits on the
state subscription, outside the executor, and at each wake takes every state waiting and
answers only the newest (valid) one: a controller that fell behind skips the backlog (counted
as ``skipped_states``) instead of answering states that are long gone. In lockstep only one
state is outstanding at a time, so every state is answered. ``answer_every_state`` answers
each one in order instead, for a replayed log and for a lockstep plant with a delay
(``delay_ticks`` > 0: it runs that many states ahead and needs every answer, in order; it stops
with an error naming this parameter if one is skipped). ``realtime_priority`` runs the node's
threads with SCHED_FIFO. Gains are tunable at run time
(``ros2 param set /controller Kp 20.0``: a double, an integer is refused); a change applies to
the next state received. Gains that break the paper's stability conditions for the plant's k1,
c1 are rejected with the condition named, unless ``allow_unstable`` is true. A state that
breaks the topic contract is ignored (``ignored_states``) with at most one warning a second.
"""

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import (
    COMMAND_TOPIC, DIAGNOSTICS_TOPIC, PARAMETER_EVENTS_TOPIC, STATE_TOPIC)
from impact_sim_ros.errors import MessageError, ParameterError
from impact_sim_ros.model.control import control_force, gain_problems
from impact_sim_ros.model.loop import newest_valid
from impact_sim_ros.model.params import ControllerGains
from impact_sim_ros.ros.messages import command_message, LOOP_QOS, parse_state, ThrottledWarning
from impact_sim_ros.ros.parameters import declare, DeclaredTypes, ParameterSpec, validate_change
from impact_sim_ros.ros.remote_parameters import RemoteParameters
from impact_sim_ros.ros.support import (
    diagnostics, PolledGroup, prepare_realtime, spin_node, SubscriptionWaiter)
from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

GAINS = (
    ParameterSpec('Kp', 15.0, 'position gain', 'N/m', 'Kp'),
    ParameterSpec('Kv', 3.0, 'velocity gain', 'N s/m', 'Kv'),
    ParameterSpec('Kf', 0.0, "impact gain on fw x1'", 's/m', 'Kf'),
    ParameterSpec('xd', 0.0, 'position set-point', 'm', 'xd'),
)
OPTIONS = (
    ParameterSpec('allow_unstable', False,
                  'accept gains that break the stability conditions (13), (15), (18)', '', '',
                  None),
    # NaN: unknown, the conditions are then checked with 0, which no valid plant undercuts.
    ParameterSpec('k1', math.nan, "the plant's spring constant, for the stability check",
                  'N/m', 'k1', None),
    ParameterSpec('c1', math.nan, "the plant's damping, for the stability check", 'N s/m',
                  'c1', None),
    ParameterSpec('plant_node', '/plant',
                  'the node whose k1 and c1 parameters k1 and c1 follow, at start and on every '
                  'change (empty: none, k1 and c1 as set)', '', '', None, read_only=True),
    ParameterSpec('answer_every_state', False,
                  'answer every state waiting, in order, not only the newest: for replaying a '
                  'recorded state stream into the controller (a regression test) and for a '
                  'lockstep plant with delay_ticks > 0, never for a realtime loop, which must '
                  'not work through a backlog', '', '', None, read_only=True),
    ParameterSpec('realtime_priority', 0,
                  'SCHED_FIFO priority of every thread of the node, the loop and the middleware '
                  'threads, with memory locked (0: normal scheduling)', '', '', '0..99',
                  read_only=True),
)
SPECS = {spec.name: spec for spec in GAINS + OPTIONS}
DIAGNOSTICS_PERIOD = 1.0
# The plant parameters the stability check needs.
PLANT_VALUES = ('k1', 'c1')


def _known(value: float):
    return None if math.isnan(value) else value


def _check(values) -> str:
    """Why a full set of controller values is unacceptable, or ''."""
    try:
        gains = ControllerGains(**{spec.name: values[spec.name] for spec in GAINS})
    except ParameterError as error:
        return str(error)
    for name in ('k1', 'c1'):
        value = values[name]
        if not math.isnan(value) and not (math.isfinite(value) and value >= 0.0):
            return f'{name} = {value!r} must be >= 0 (or NaN: unknown)'
    if values['allow_unstable']:
        return ''
    problems = gain_problems(gains, _known(values['k1']), _known(values['c1']))
    if problems:
        unknown = [name for name in ('k1', 'c1') if math.isnan(values[name])]
        note = f' (with {" and ".join(unknown)} unknown, taken as 0)' if unknown else ''
        return '; '.join(problems) + note + '; set allow_unstable to accept'
    return ''


class ControllerNode(DeclaredTypes, Node):
    """Thin ROS wrapper around ``impact_sim_ros.model.control.control_force``."""

    parameter_specs = SPECS

    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        values = declare(self, GAINS + OPTIONS)
        reason = _check(values)
        if reason:
            raise ParameterError(reason)
        self.gains = ControllerGains(**{spec.name: values[spec.name] for spec in GAINS})
        self.warn_ignored = ThrottledWarning(self.get_logger(), 'ignored state')
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.command_publisher = self.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
        # Never taken by the executor: the answering thread waits on it alone.
        self.state_subscription = self.create_subscription(
            JointState, STATE_TOPIC, self._on_state, LOOP_QOS, callback_group=PolledGroup())
        self.diagnostics_publisher = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.commands = 0
        self.ignored_states = 0
        self.skipped_states = 0
        self.window_commands = 0
        self.window_start = time.monotonic()
        self.last_state_at = None
        priority = prepare_realtime(self, values['realtime_priority'])
        self.answer_every_state = values['answer_every_state']
        self.plant_node = values['plant_node']
        if self.plant_node:
            self.plant_values = RemoteParameters(self, self.plant_node, PLANT_VALUES,
                                                 self._follow_plant)
            self.create_subscription(ParameterEvent, PARAMETER_EVENTS_TOPIC,
                                     self.plant_values.on_event, 100)
        self.answering = SubscriptionWaiter('controller-states', self, self.state_subscription,
                                            self._on_states, priority)
        self.get_logger().info(f'controller ready: {self.gains}')
        self.answering.start()

    def destroy_node(self):
        """Stop the answering thread before the node's entities go."""
        self.answering.stop()
        return super().destroy_node()

    def _validate_parameters(self, parameters):
        return validate_change(parameters, SPECS, lambda values: _check(values) or None,
                               lambda name: self.get_parameter(name).value,
                               self.describe_parameter)

    def _apply_parameters(self, parameters):
        if any(parameter.name in SPECS for parameter in parameters):
            self.gains = ControllerGains(
                **{spec.name: self.get_parameter(spec.name).value for spec in GAINS})

    # -- the plant's k1 and c1 ------------------------------------------------------------

    def _follow_plant(self, values) -> None:
        """Take the plant's k1 and c1 as this node's, unless they make the gains unstable."""
        updates = [Parameter(name, Parameter.Type.DOUBLE, float(value))
                   for name, value in values.items()
                   if isinstance(value, float) and math.isfinite(value)
                   and value != self.get_parameter(name).value]
        if not updates:
            return
        result = self.set_parameters_atomically(updates)
        taken = ', '.join(f'{update.name} = {update.value:g}' for update in updates)
        if result.successful:
            self.get_logger().info(f"stability check with the plant's {taken} "
                                   f'({self.plant_node})')
        else:
            self.get_logger().warn(f"the plant's {taken} ({self.plant_node}) is not taken: "
                                   f'{result.reason}')

    # -- the states -------------------------------------------------------------------------

    def _on_states(self, messages) -> None:
        """Answer the newest valid state of those waiting; the older ones are skipped."""
        if self.answer_every_state:
            for message in messages:
                self._on_state(message)
            return
        sample, skipped, errors = newest_valid(messages, parse_state)
        for error in errors:
            self._ignore(error)
        if sample is not None:
            self.skipped_states += skipped
            self._answer(sample)

    def _on_state(self, message: JointState) -> None:
        """Answer one state, or ignore it (counted, warned) if it breaks the topic contract."""
        try:
            sample = parse_state(message)
        except MessageError as error:
            self._ignore(error)
            return
        self._answer(sample)

    def _ignore(self, error: ValueError) -> None:
        self.ignored_states += 1
        self.warn_ignored(error)

    def _answer(self, sample) -> None:
        force = control_force(sample.x1, sample.v1, sample.fw, self.gains)
        self.command_publisher.publish(command_message(sample.stamp_ns, force))
        self.commands += 1
        self.window_commands += 1
        self.last_state_at = time.monotonic()

    def _publish_diagnostics(self):
        now = time.monotonic()
        rate = self.window_commands / max(now - self.window_start, 1e-9)
        self.window_commands = 0
        self.window_start = now
        silent = math.inf if self.last_state_at is None else now - self.last_state_at
        level = DiagnosticStatus.OK if silent < 1.0 else DiagnosticStatus.WARN
        message = 'running' if silent < 1.0 else f'no state for {silent:.1f} s'
        figures = {'commands': self.commands, 'command_rate_hz': rate,
                   'ignored_states': self.ignored_states,
                   'skipped_states': self.skipped_states, 'Kp': self.gains.Kp,
                   'Kv': self.gains.Kv, 'Kf': self.gains.Kf, 'xd': self.gains.xd}
        self.diagnostics_publisher.publish(diagnostics(self, level, message, figures))


def main(args=None):
    return spin_node(ControllerNode, 'controller', args)


if __name__ == '__main__':
    sys.exit(main())
