"""
The loop's messages in rclpy: building and checking them, QoS profiles, classes by type name.

The names, types and fields are the contract of ``impact_sim_ros.contract``.

A message that breaks the contract is dropped by its receiver, counted, and reported by a
``ThrottledWarning``: at most one log line a second however many come.
"""

import importlib
import math
import time
from typing import NamedTuple, Optional, Sequence

from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import (
    CLOCK_QOS as CLOCK_QOS_SPEC, FRAME, JOINT_NAMES, LOOP_QOS as LOOP_QOS_SPEC, QosSpec)
from impact_sim_ros.errors import MessageError, one_line
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState


def qos_profile(spec: QosSpec) -> QoSProfile:
    """Return the rclpy profile of a contract's QoS."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=spec.depth,
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliable
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.transient_local
                    else DurabilityPolicy.VOLATILE))


LOOP_QOS = qos_profile(LOOP_QOS_SPEC)
CLOCK_QOS = qos_profile(CLOCK_QOS_SPEC)


def stamp_from_ns(ns: int) -> Time:
    """Return a builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def ns_from_stamp(stamp: Time) -> int:
    """Return the integer nanoseconds of a builtin_interfaces/Time."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def state_message(stamp_ns: int, x, fw: float) -> JointState:
    """Return the JointState of one plant state ``x`` = (x1, x1', x2, x2')."""
    message = JointState()
    message.header.stamp = stamp_from_ns(stamp_ns)
    message.header.frame_id = FRAME
    message.name = list(JOINT_NAMES)
    message.position = [x[0], x[2]]
    message.velocity = [x[1], x[3]]
    message.effort = [-fw, fw]
    return message


class PlantSample(NamedTuple):
    """What the controller needs from one state message."""

    stamp_ns: int
    x1: float
    v1: float
    x2: float
    v2: float
    fw: float

    @property
    def x(self):
        """Return the state (x1, x1', x2, x2')."""
        return (self.x1, self.v1, self.x2, self.v2)


def parse_state(message: JointState) -> PlantSample:
    """
    Read a state message, or raise ``ValueError`` saying which field breaks the contract.

    The controller uses only what one message carries: the contact force comes with it.
    """
    names = tuple(message.name)
    if names != JOINT_NAMES:
        raise MessageError(f'name = {list(names)} must be {list(JOINT_NAMES)}')
    for field in ('position', 'velocity', 'effort'):
        values = getattr(message, field)
        if len(values) != 2:
            raise MessageError(f'{field} has {len(values)} entries, must have 2')
        if not all(math.isfinite(value) for value in values):
            raise MessageError(f'{field} = {list(values)} must be finite')
    return PlantSample(stamp_ns=ns_from_stamp(message.header.stamp),
                       x1=message.position[0], v1=message.velocity[0],
                       x2=message.position[1], v2=message.velocity[1],
                       fw=message.effort[1])


def command_message(stamp_ns: int, force: float) -> WrenchStamped:
    """Return the command answering the state stamped ``stamp_ns``."""
    message = WrenchStamped()
    message.header.stamp = stamp_from_ns(stamp_ns)
    message.header.frame_id = FRAME
    message.wrench.force.x = force
    return message


def parse_command(message: WrenchStamped, max_force: Optional[float] = None) -> float:
    """
    Return the force of a command, or raise ``ValueError`` naming the rule it breaks.

    Only ``wrench.force.x`` acts on the one-dimensional plant; the other components must be 0
    so that a command meant for another robot is not taken for ours.
    """
    force = message.wrench.force.x
    if not math.isfinite(force):
        raise MessageError(f'wrench.force.x = {force!r} must be finite')
    if max_force is not None and abs(force) > max_force:
        raise MessageError(f'|wrench.force.x| = {abs(force)!r} exceeds max_force = {max_force!r}')
    wrench = message.wrench
    others = (wrench.force.y, wrench.force.z, wrench.torque.x, wrench.torque.y,
              wrench.torque.z)
    if any(value != 0.0 for value in others):
        raise MessageError('wrench components other than force.x must be 0')
    return force


class ThrottledWarning:
    """
    Log a warning about dropped messages at most once per ``period`` seconds.

    rclpy's ``warn(..., throttle_duration_sec=...)`` costs about 0.7 ms per call even when it
    prints nothing (it inspects the caller's frame every time): a flood of a few thousand bad
    messages a second would then take the whole loop. This checks the time first, and the line
    it prints counts the ones it kept quiet about.
    """

    def __init__(self, logger, what: str, period: float = 1.0):
        self.logger = logger
        self.what = what
        self.period = period
        self.quiet = 0
        self._next_at = -math.inf

    def __call__(self, reason) -> None:
        now = time.monotonic()
        if now < self._next_at:
            self.quiet += 1
            return
        more = f' ({self.quiet} more since the last warning)' if self.quiet else ''
        self.logger.warn(f'{self.what}: {reason}{more}')
        self.quiet = 0
        self._next_at = now + self.period


# The interface kinds of ROS 2 type names: topics of service events and actions have srv and
# action types (``std_srvs/srv/Empty_Event``).
INTERFACE_KINDS = ('msg', 'srv', 'action')


def message_class(type_name: str, kinds: Sequence[str] = ('msg',)) -> type:
    """
    Return the rclpy class of the ROS type ``type_name`` (``package/msg/Type``).

    Parameters
    ----------
    type_name : str
        As a topic's type or a log's schema names it.
    kinds : sequence of str
        The interface kinds accepted as its middle part (``INTERFACE_KINDS`` for any topic's).

    Raises
    ------
    MessageError
        If the name is not of that form or the class cannot be imported (its package is not
        installed, or its libraries are missing).

    """
    parts = type_name.split('/')
    if len(parts) != 3 or parts[1] not in kinds or not all(part.isidentifier() for part in parts):
        raise MessageError(f'type {type_name!r} is not of the form '
                           f'package/{"|".join(kinds)}/Type')
    package, kind, name = parts
    try:
        module = importlib.import_module(f'{package}.{kind}')
    except Exception as error:  # ImportError, or a message package whose libraries are missing
        reason = one_line(error)
        raise MessageError(f'message type {type_name} is not available (cannot import '
                           f'{package}.{kind}: {reason})') from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise MessageError(f'message type {type_name} is not available (no {name} in '
                           f'{package}.{kind})')
    return cls
