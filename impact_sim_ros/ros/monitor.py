"""
The node of ``impact-sim run``: it receives ``/plant/state``, sees the graph, starts the plant.

rclpy and the message packages are imported when a ``Monitor`` is built, not with this module.
"""

import time
from typing import List, Optional, Tuple

from impact_sim_ros.contract import COMMAND_TOPIC, PAUSE_SERVICE, STATE_TOPIC

NODE_NAME = 'impact_sim_run'
# The executor's wait: the longest a signal or a dead process goes unnoticed [s].
SPIN_PERIOD = 0.05
# The verb's own receive queue: deep enough for 10 s at 1 kHz, should printing stall it.
STATE_QUEUE_DEPTH = 10000


class Monitor:
    """This process's node: receives the states, serves the progress, starts the plant."""

    def __init__(self, context, rate: float):
        # rclpy and the message packages load here, not when the CLI starts.
        from impact_sim_ros.ros.messages import LOOP_QOS, parse_state
        from impact_sim_ros.ros.support import PolledGroup, take_waiting
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import JointState
        from std_srvs.srv import SetBool

        self._parse_state = parse_state
        self._take_waiting = take_waiting
        self._set_bool = SetBool
        self.period_ns = 1e9 / rate
        self.node = Node(NODE_NAME, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        qos = QoSProfile(history=LOOP_QOS.history, depth=STATE_QUEUE_DEPTH,
                         reliability=LOOP_QOS.reliability, durability=LOOP_QOS.durability)
        # Polled, not taken by the executor (``spin_once``): an executor wake per state cost
        # this process a fifth of a core at 1 kHz, which the realtime loop beside it lacked.
        self.subscription = self.node.create_subscription(
            JointState, STATE_TOPIC, self._on_state, qos, callback_group=PolledGroup())
        self.pause_client = self.node.create_client(SetBool, PAUSE_SERVICE)
        self.rows: List[Tuple[float, ...]] = []
        self.last_stamp_ns: Optional[int] = None
        self.duplicates = 0
        self.missing = 0
        self.invalid = 0
        self.first_at: Optional[float] = None
        self.last_at: Optional[float] = None

    def _on_state(self, message):
        try:
            sample = self._parse_state(message)
        except ValueError:
            self.invalid += 1
            return
        if self.last_stamp_ns is not None:
            if sample.stamp_ns <= self.last_stamp_ns:
                # Lockstep re-sends a state that waited long for its command.
                self.duplicates += 1
                return
            self.missing += max(
                0, round((sample.stamp_ns - self.last_stamp_ns) / self.period_ns) - 1)
        now = time.monotonic()
        if self.first_at is None:
            self.first_at = now
        self.last_at = now
        self.last_stamp_ns = sample.stamp_ns
        self.rows.append((sample.stamp_ns / 1e9, sample.x1, sample.v1, sample.x2, sample.v2,
                          sample.fw))

    def spin_once(self):
        """Handle what is ready, waiting at most SPIN_PERIOD s for something; take the states."""
        self.executor.spin_once(timeout_sec=SPIN_PERIOD)
        for message, _ in self._take_waiting(self.subscription):
            self._on_state(message)

    def intruders(self) -> List[str]:
        """Return nodes other than ours that would take part in the loop."""
        found = []
        for topic, ours in ((STATE_TOPIC, 'plant'), (COMMAND_TOPIC, 'controller')):
            names = [info.node_namespace.rstrip('/') + '/' + info.node_name
                     for info in self.node.get_publishers_info_by_topic(topic)]
            if len(names) > 1:
                found.append(f'{len(names)} publishers on {topic} ({", ".join(names)}), '
                             f'expected only /{ours}')
        return found

    def destroy(self):
        """Destroy the node and the executor."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0.0)
