"""
The scene node: the live view of the loop, ``/plant/markers`` and ``/plant/energy``.

At ``display_rate`` [Hz] of simulation time it shows one state of ``/plant/state``: the first
whose stamp reaches each multiple of 1/display_rate (``analysis.scene.FrameClock``), as a
MarkerArray of the bodies, the wall at rest, the set-point and the contact force, and as the
energy row (V, its dissipation terms, the contact state), both stamped with that state's stamp
(layouts in ``impact_sim_ros.contract``). Simulation time rather than wall time: a lockstep
run shows the same states however fast it runs (a recording is reproducible, a test can
check it), and in realtime the two are the same.

The 1 kHz loop pays nothing for it. The state subscription is serialized (``raw``), keep-last
(``contract.SCENE_STATE_QOS``: the plant's writer never waits for it) and taken every
``POLL_PERIOD`` s by a thread of its own (``support.take_waiting``, outside the executor);
of the states taken only the stamp is read from the bytes, and only a state that is shown is
deserialized. Every thread of the process runs with SCHED_IDLE (``idle_scheduling``; at nice
``NICENESS`` without it). ``benchmarks/bench_scene.py`` and ``bench_view.py`` measure the
plant's period and command delay with and without this node.

Parameters. The plant's physics (m1 ... p) and the controller's gains (Kp ... xd) are the
node's own parameters, which follow ``plant_node`` and ``controller_node`` (through their
parameter services at start, then their ``/parameter_events``); with a name empty they keep
the values given. The node creates its two publishers only once every node it follows has
answered, so that no frame shows a V of parameters that are not the loop's: a run waits for
those publishers (``orchestration.closed_loop.SCENE_ENDPOINTS``).
"""

import math
import os
import sys
import threading
from typing import Dict

from geometry_msgs.msg import Point
from impact_sim_ros.analysis.scene import energy_row, FrameClock, scene_shapes
from impact_sim_ros.bag.writer import stamp_ns
from impact_sim_ros.contract import (
    DEFAULT_DISPLAY_RATE, DEFAULT_FORCE_SCALE, ENERGY_FIELDS, ENERGY_LABEL, ENERGY_TOPIC, FRAME,
    MARKERS_TOPIC, PARAMETER_EVENTS_TOPIC, SCENE_STATE_QOS, STATE_TOPIC)
from impact_sim_ros.errors import MessageError, ParameterError
from impact_sim_ros.model.lyapunov import equilibrium
from impact_sim_ros.model.params import ControllerGains, PlantParams
from impact_sim_ros.ros.controller_node import GAINS
from impact_sim_ros.ros.messages import parse_state, qos_profile, stamp_from_ns, ThrottledWarning
from impact_sim_ros.ros.parameters import declare, DeclaredTypes, ParameterSpec, validate_change
from impact_sim_ros.ros.plant_parameters import PHYSICS
from impact_sim_ros.ros.remote_parameters import RemoteParameters
from impact_sim_ros.ros.support import (
    idle_scheduling, LoopThread, PolledGroup, spin_node, take_waiting)
from rcl_interfaces.msg import ParameterEvent
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

VIEW = (
    ParameterSpec('display_rate', DEFAULT_DISPLAY_RATE,
                  "frames per second of simulation time (the states' stamps)", 'Hz', '',
                  '> 0'),
    ParameterSpec('force_scale', DEFAULT_FORCE_SCALE,
                  'length of the contact force arrow per newton of fw', 'm/N', '', '> 0'),
    ParameterSpec('plant_node', '/plant',
                  'the node whose m1 ... p these parameters follow (empty: none, as set)', '',
                  '', None, read_only=True),
    ParameterSpec('controller_node', '/controller',
                  'the node whose Kp, Kv, Kf, xd these parameters follow (empty: none, as '
                  'set)', '', '', None, read_only=True),
    ParameterSpec('idle_scheduling', True,
                  'run every thread with SCHED_IDLE, taking only CPU that no other process '
                  'wants (false: nice 10, so that a lockstep run, which leaves no CPU spare on '
                  'a busy machine, still shows every frame)', '', '', None, read_only=True),
)
SPECS = {spec.name: spec for spec in PHYSICS + GAINS + VIEW}
PLANT_NAMES = tuple(spec.name for spec in PHYSICS)
GAIN_NAMES = tuple(spec.name for spec in GAINS)
# The states are taken this often [s of wall time]: at most SCENE_STATE_QOS.depth states may
# wait in between (1 s at 1 kHz).
POLL_PERIOD = 0.02
PUBLISH_QOS = 10
# The node runs at this nice value when not idle (``idle_scheduling`` false, as in lockstep):
# a view must yield the CPU to the loop's processes on a busy machine (benchmarks/bench_scene.py:
# at nice 0 beside a loaded 2-core machine the plant's period p99 grew several-fold).
NICENESS = 10


def _model(values) -> tuple:
    """Return the plant, gains and equilibrium of a full set of values, or raise."""
    plant = PlantParams(**{name: values[name] for name in PLANT_NAMES})
    gains = ControllerGains(**{name: values[name] for name in GAIN_NAMES})
    return plant, gains, equilibrium(plant, gains)


def _check(values) -> str:
    """Why a full set of the node's values cannot give V, or ''."""
    try:
        _model(values)
    except (ParameterError, ValueError) as error:
        return str(error)
    return ''


def markers_message(stamp_ns_: int, x1: float, x2: float, fw: float, xd: float,
                    force_scale: float) -> MarkerArray:
    """Return the MarkerArray of one state (``analysis.scene.scene_shapes``)."""
    stamp = stamp_from_ns(stamp_ns_)
    markers = []
    for shape in scene_shapes(x1, x2, fw, xd, force_scale):
        marker = Marker()
        marker.header.stamp = stamp
        marker.header.frame_id = FRAME
        marker.ns = shape.ns
        marker.id = 0
        marker.action = Marker.ADD if shape.shown else Marker.DELETE
        marker.pose.orientation.w = 1.0
        marker.scale.x, marker.scale.y, marker.scale.z = shape.size
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = shape.color
        if shape.kind == 'arrow':
            marker.type = Marker.ARROW
            start, end = shape.points
            marker.points = [_point(start), _point(end)]
        else:
            marker.type = Marker.CUBE
            marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (
                shape.center)
        markers.append(marker)
    return MarkerArray(markers=markers)


def _point(xyz) -> Point:
    return Point(x=xyz[0], y=xyz[1], z=xyz[2])


def energy_message(row) -> Float64MultiArray:
    """Return the Float64MultiArray of one energy row (layout: ``contract.ENERGY_FIELDS``)."""
    message = Float64MultiArray()
    message.layout.dim = [MultiArrayDimension(label=ENERGY_LABEL, size=len(ENERGY_FIELDS),
                                              stride=len(ENERGY_FIELDS))]
    message.layout.data_offset = 0
    message.data = [float(value) for value in row]
    return message


class SceneNode(DeclaredTypes, Node):
    """Thin ROS wrapper around ``impact_sim_ros.analysis.scene``."""

    parameter_specs = SPECS

    def __init__(self, **kwargs):
        super().__init__('scene', **kwargs)
        values = declare(self, PHYSICS + GAINS + VIEW)
        reason = _check(values)
        if reason:
            raise ParameterError(reason)
        if values['idle_scheduling']:
            refused = idle_scheduling()  # before the polling thread starts: it inherits it
            if refused:
                self.get_logger().warn(
                    f'idle_scheduling not granted, running at nice {NICENESS}: {refused}')
        self.plant, self.gains, self.rest = _model(values)
        self.force_scale = values['force_scale']
        self.clock = FrameClock(values['display_rate'])
        self.warn_ignored = ThrottledWarning(self.get_logger(), 'ignored state')
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.frames = 0
        self.states_taken = 0
        self.ignored_states = 0
        self.markers_publisher = None
        self.energy_publisher = None
        # Polled, never in the executor's wait set: taken POLL_PERIOD s at a time.
        self.state_subscription = self.create_subscription(
            JointState, STATE_TOPIC, _never_called, qos_profile(SCENE_STATE_QOS), raw=True,
            callback_group=PolledGroup())
        self.followed = [RemoteParameters(self, remote, names, self._follow)
                         for remote, names in ((values['plant_node'], PLANT_NAMES),
                                               (values['controller_node'], GAIN_NAMES))
                         if remote]
        if self.followed:
            self.create_subscription(ParameterEvent, PARAMETER_EVENTS_TOPIC,
                                     self._on_parameter_event, 100)
        self.lock = threading.Lock()
        self._create_publishers_when_known()
        self.polling = StatePolling(self)
        self.polling.start()

    def destroy_node(self):
        """Stop the polling thread before the node's entities go."""
        self.polling.stop()
        return super().destroy_node()

    # -- parameters -----------------------------------------------------------------------

    def _validate_parameters(self, parameters):
        return validate_change(parameters, SPECS, lambda values: _check(values) or None,
                               lambda name: self.get_parameter(name).value,
                               self.describe_parameter)

    def _apply_parameters(self, parameters):
        with self.lock:  # the polling thread sees the old values or the new ones, not a mix
            self._apply_parameters_locked({parameter.name for parameter in parameters})

    def _apply_parameters_locked(self, names) -> None:
        if names & set(PLANT_NAMES + GAIN_NAMES):
            self.plant, self.gains, self.rest = _model(
                {name: self.get_parameter(name).value for name in PLANT_NAMES + GAIN_NAMES})
        if 'display_rate' in names:
            self.clock.set_rate(self.get_parameter('display_rate').value)
        if 'force_scale' in names:
            self.force_scale = self.get_parameter('force_scale').value

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        for followed in self.followed:
            followed.on_event(event)

    def _follow(self, values: Dict[str, object]) -> None:
        """Take a followed node's values as this node's (refused ones are warned about)."""
        updates = [Parameter(name, Parameter.Type.DOUBLE, float(value))
                   for name, value in values.items()
                   if isinstance(value, float) and math.isfinite(value)
                   and value != self.get_parameter(name).value]
        if updates:
            result = self.set_parameters_atomically(updates)
            if not result.successful:
                taken = ', '.join(f'{update.name} = {update.value:g}' for update in updates)
                self.get_logger().warn(f'not taken: {taken}: {result.reason}')
        self._create_publishers_when_known()

    def _create_publishers_when_known(self) -> None:
        if self.markers_publisher is not None:
            return
        if not all(followed.known for followed in self.followed):
            return
        # The markers' publisher last: the polling thread takes it as the sign of both.
        self.energy_publisher = self.create_publisher(Float64MultiArray, ENERGY_TOPIC,
                                                      PUBLISH_QOS)
        self.markers_publisher = self.create_publisher(MarkerArray, MARKERS_TOPIC, PUBLISH_QOS)
        self.get_logger().info(
            f'scene ready: {MARKERS_TOPIC} and {ENERGY_TOPIC} at '
            f'{self.clock.rate:g} Hz of simulation time; {self.plant}, {self.gains}')

    # -- the states -----------------------------------------------------------------------

    def poll(self) -> None:
        """Take every state waiting; show those that are due (only they are deserialized)."""
        if self.markers_publisher is None or not self._matched():
            return  # the states wait in the subscription's queue (SCENE_STATE_QOS)
        taken = take_waiting(self.state_subscription)
        self.states_taken += len(taken)
        for data, _ in taken:
            stamp = stamp_ns(data)
            with self.lock:
                if stamp is None or not self.clock.due(stamp):
                    continue
                try:
                    sample = parse_state(deserialize_message(data, JointState))
                except MessageError as error:
                    self.ignored_states += 1
                    self.warn_ignored(error)
                    continue
                self._show(sample)

    def _matched(self) -> bool:
        """
        Before the first frame: whether both publishers matched every subscription in the graph.

        A subscription matching a publisher does not mean that the publisher has matched it:
        a recorder ready with the scene's publishers matched could still miss a frame sent at
        once, the first state of a lockstep run. Later subscribers (a viewer) are not waited
        for.
        """
        if self.frames:
            return True
        return all(publisher.get_subscription_count()
                   >= self.count_subscribers(publisher.topic_name)
                   for publisher in (self.markers_publisher, self.energy_publisher))

    def _show(self, sample) -> None:
        self.markers_publisher.publish(markers_message(
            sample.stamp_ns, sample.x1, sample.x2, sample.fw, self.gains.xd, self.force_scale))
        self.energy_publisher.publish(energy_message(energy_row(
            sample.stamp_ns, sample.x, sample.fw, self.plant, self.gains, self.rest)))
        self.frames += 1


class StatePolling(LoopThread):
    """
    Every ``POLL_PERIOD`` s, the scene's ``poll``: outside the executor, without a wait set.

    The executor's wait over the node's services, clients and timers cost about as much as the
    states themselves (the node's main thread took 12 % of a core with a timer at 50 Hz); a
    sleep and one take of all that waits costs a fraction of it.
    """

    def __init__(self, node: SceneNode):
        super().__init__('scene-states', node)
        self.node = node

    def loop(self) -> None:
        while not self.stopping.wait(POLL_PERIOD) and self.running():
            try:
                self.node.poll()
            except InvalidHandle:
                return  # the node is being destroyed
            except Exception as error:  # noqa: B902 - the loop must outlive one bad message
                self.report(f'taking from {STATE_TOPIC}', error)


def lower_priority() -> None:
    """
    Run every thread of the process, and every thread it starts from now on, at ``NICENESS``.

    On Linux a nice value is a thread's, inherited by the threads it creates: called before
    ``rclpy.init``, it covers the middleware's threads too, and those that importing NumPy
    started (OpenBLAS's) are set one by one.
    """
    for name in os.listdir('/proc/self/task'):
        try:
            thread = int(name)
            os.setpriority(os.PRIO_PROCESS, thread,
                           max(os.getpriority(os.PRIO_PROCESS, thread), NICENESS))
        except OSError:
            pass  # ended meanwhile, or not allowed: it runs at the priority it was given


def _never_called(data):
    """Stand in for a callback: the executor never runs those of polled subscriptions."""


def main(args=None):
    lower_priority()
    return spin_node(SceneNode, 'scene', args)


if __name__ == '__main__':
    sys.exit(main())
