"""
A controller for the tests that answers states late, by ``--delay`` seconds of simulation time.

It computes the law (3) from each state as the package's controller does, but answers a state
stamped t only once it has seen a state stamped t + ``--delay`` or later: a loop whose feedback
is old, which the analysis must judge ``degraded``. The first state of a run (and after a
reset) is answered at once: the realtime plant starts its clock on that answer. Not part of
the package: a slow controller is a fault to test against, not a feature.

The delay is counted in the stamps it answers, as the plant counts a command's age, not on
its own clock: a delay kept on the wall clock (answer each state ``--delay`` s after it
arrived) grew by every stall of the process, and on a busy machine the loop's answers went
stale past any bound the test could set. Like the package's controller it takes every state
waiting at once outside the executor (``support.SubscriptionWaiter``) and answers only the
newest one that is due, so a stall leaves no backlog behind.

    python3 late_controller.py --delay 0.1 --ros-args --params-file config/case3.yaml
"""

import argparse
import collections
import sys

from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.params import ControllerGains
from impact_sim_ros.ros.messages import command_message, LOOP_QOS, parse_state
from impact_sim_ros.ros.support import PolledGroup, SubscriptionWaiter
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState


class LateController(Node):
    """Answer the newest state that is ``delay`` s older than the newest one seen."""

    def __init__(self, delay: float):
        super().__init__('controller')
        values = {name: self.declare_parameter(name, default).value
                  for name, default in (('Kp', 15.0), ('Kv', 3.0), ('Kf', 0.0), ('xd', 0.0))}
        self.gains = ControllerGains(**values)
        self.delay_ns = int(round(delay * 1e9))
        self.waiting = collections.deque()  # (stamp_ns, force), oldest first
        self.newest_ns = None  # the newest stamp seen since the start or a reset
        self.publisher = self.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
        subscription = self.create_subscription(
            JointState, STATE_TOPIC, lambda message: None, LOOP_QOS,
            callback_group=PolledGroup())
        self.answering = SubscriptionWaiter('late-controller-states', self, subscription,
                                            self._on_states)
        self.answering.start()

    def _on_states(self, messages) -> None:
        due = None
        for message in messages:
            sample = parse_state(message)
            force = control_force(sample.x1, sample.v1, sample.fw, self.gains)
            if self.newest_ns is None or sample.stamp_ns < self.newest_ns:
                # The first state, or the plant was reset: its time starts again.
                self.waiting.clear()
                due = (sample.stamp_ns, force)
            else:
                self.waiting.append((sample.stamp_ns, force))
            self.newest_ns = sample.stamp_ns
        while self.waiting and self.waiting[0][0] + self.delay_ns <= self.newest_ns:
            due = self.waiting.popleft()
        if due is not None and self.context.ok():
            self.publisher.publish(command_message(*due))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--delay', type=float, required=True,
                        help='[s] of simulation time')
    args, ros_arguments = parser.parse_known_args()
    rclpy.init(args=[sys.argv[0], *ros_arguments])
    node = LateController(args.delay)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.answering.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
