"""
A controller for the tests that answers every state late, by ``--delay`` seconds of wall time.

It computes the law (3) from each state as the package's controller does, but publishes the
command only ``--delay`` s after the state arrived: a loop whose feedback is old, which the
analysis must judge ``degraded``. Not part of the package: a slow controller is a fault to
test against, not a feature.

    python3 late_controller.py --delay 0.1 --ros-args --params-file config/case3.yaml
"""

import argparse
import collections
import sys
import threading
import time

from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.params import ControllerGains
from impact_sim_ros.ros.messages import command_message, LOOP_QOS, parse_state
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState


class LateController(Node):
    """Answer each state ``delay`` s after it arrived, by the law with the node's gains."""

    def __init__(self, delay: float):
        super().__init__('controller')
        values = {name: self.declare_parameter(name, default).value
                  for name, default in (('Kp', 15.0), ('Kv', 3.0), ('Kf', 0.0), ('xd', 0.0))}
        self.gains = ControllerGains(**values)
        self.delay = delay
        self.due = collections.deque()
        self.wake = threading.Condition()
        self.publisher = self.create_publisher(WrenchStamped, COMMAND_TOPIC, LOOP_QOS)
        self.create_subscription(JointState, STATE_TOPIC, self._on_state, LOOP_QOS)
        self.running = True
        self.sender = threading.Thread(target=self._send, daemon=True)
        self.sender.start()

    def _on_state(self, message: JointState) -> None:
        sample = parse_state(message)
        force = control_force(sample.x1, sample.v1, sample.fw, self.gains)
        with self.wake:
            self.due.append((time.monotonic() + self.delay, sample.stamp_ns, force))
            self.wake.notify()

    def _send(self) -> None:
        while self.running:
            with self.wake:
                while self.running and not self.due:
                    self.wake.wait(0.1)
                if not self.due:
                    continue
                at, stamp_ns, force = self.due[0]
                wait = at - time.monotonic()
                if wait > 0.0:
                    self.wake.wait(wait)
                    continue
                self.due.popleft()
            if self.context.ok():
                self.publisher.publish(command_message(stamp_ns, force))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--delay', type=float, required=True, help='[s] of wall time')
    args, ros_arguments = parser.parse_known_args()
    rclpy.init(args=[sys.argv[0], *ros_arguments])
    node = LateController(args.delay)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.running = False
        node.sender.join(1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
