"""
The node of ``impact-sim replay``: raw publishers of a log's topics, and the pacing subscription.

rclpy and the message packages are imported when a ``Replayer`` is built, not with this
module, so that ``impact-sim replay --help`` needs no ROS.
"""

import time
from typing import List, Optional

from impact_sim_ros.contract import LOOP_QOS
from impact_sim_ros.errors import ReplayError

NODE_NAME = 'impact_sim_replay'
# The loop's depth.
QUEUE_DEPTH = LOOP_QOS.depth
ACK_TIMEOUT = 5.0
ANSWER_TIMEOUT = 2.0
STALL_TIMEOUT = 10.0
WAIT_POLL = 0.02


class Replayer:
    """This process's node: one raw publisher per topic, the optional pacing subscription."""

    # plan: the verb's Plan (topics with their message types, the messages in order); progress:
    # its progress line. Duck-typed: this layer does not import the CLI.
    def __init__(self, context, plan, pace_topic: Optional[str], window: int):
        from rclpy.duration import Duration
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.plan = plan
        self.qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self.ack_timeout = Duration(seconds=ACK_TIMEOUT)
        self.node = Node(NODE_NAME, context=context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.publishers = [self.node.create_publisher(topic.message_type, topic.name, self.qos)
                           for topic in plan.topics]
        self.pace_topic = pace_topic
        self.window = window
        self.pace_type = None
        self.pace_subscription = None
        self.answers = 0
        self.last_answer_at = None
        self.sent = 0
        self.sent_per_topic = [0] * len(plan.topics)
        self.unacked: List[str] = []
        self.drain = True

    # -- waiting --

    def _on_answer(self, message) -> None:
        self.answers += 1
        self.last_answer_at = time.monotonic()

    def _subscribe_pace(self, type_name: str) -> None:
        from impact_sim_ros.ros.messages import message_class
        from rclpy.qos import QoSProfile
        depth = max(QUEUE_DEPTH, 2 * self.window)
        qos = QoSProfile(history=self.qos.history, depth=depth, reliability=self.qos.reliability,
                         durability=self.qos.durability)
        self.pace_type = type_name
        self.pace_subscription = self.node.create_subscription(
            message_class(type_name), self.pace_topic, self._on_answer, qos, raw=True)

    def missing(self, wait_for: int) -> List[str]:
        """Return what the start still waits for (empty when ready)."""
        missing = []
        primary = self.plan.primary.name
        matched = self.publishers[0].get_subscription_count()
        if matched < wait_for:
            missing.append(f'{wait_for} subscriber(s) on {primary} (have {matched})')
        if self.pace_topic is not None:
            if self.pace_subscription is None:
                types = sorted({info.topic_type for info in
                                self.node.get_publishers_info_by_topic(self.pace_topic)})
                if len(types) == 1:
                    try:
                        self._subscribe_pace(types[0])
                    except ValueError as error:
                        raise ReplayError(f'--pace-topic {self.pace_topic}: {error}') from None
                elif len(types) > 1:
                    raise ReplayError(f'--pace-topic {self.pace_topic}: publishers of several '
                                      f'types ({", ".join(types)})')
            if (self.pace_subscription is None
                    or self.pace_subscription.get_publisher_count() < 1):
                missing.append(f'a publisher on {self.pace_topic} (--pace-topic)')
        return missing

    def wait_until_ready(self, wait_for: int, timeout: Optional[float], stream) -> float:
        """Wait for the subscribers and the pacing publisher; return the time waited [s]."""
        started = time.monotonic()
        announced = False
        while True:
            missing = self.missing(wait_for)
            if not missing:
                return time.monotonic() - started
            if not announced:
                print(f'waiting for:    {", ".join(missing)} ...', file=stream, flush=True)
                announced = True
            if timeout is not None and time.monotonic() - started > timeout:
                raise ReplayError(f'not ready after {timeout:g} s (--wait-timeout), waiting '
                                  f'for: {", ".join(missing)}')
            self.executor.spin_once(timeout_sec=WAIT_POLL)

    def other_publishers(self) -> List[str]:
        """Return the replayed topics that other nodes publish too."""
        found = []
        for topic, publisher in zip(self.plan.topics, self.publishers):
            others = self.node.count_publishers(topic.name) - 1
            if others > 0:
                found.append(f'{topic.name} ({others})')
        return found

    # -- publishing --

    def _drain(self) -> None:
        """Count the answers already received, without the executor's per-message cost."""
        subscription = self.pace_subscription
        taken = 0
        try:
            # What the executor does per message (Executor._take_subscription), in a loop.
            with subscription.handle:
                while subscription.handle.take_message(subscription.msg_type, True) is not None:
                    taken += 1
        except AttributeError:  # another rclpy: the executor alone then
            self.drain = False
        if taken:
            self.answers += taken
            self.last_answer_at = time.monotonic()

    def _pace(self) -> None:
        """Block until fewer than ``window`` primary messages are unanswered."""
        if self.sent_per_topic[0] - self.answers < self.window:
            return
        since = time.monotonic()
        while True:
            if self.drain:
                self._drain()
            if self.sent_per_topic[0] - self.answers < self.window:
                return
            # Waits until an answer is there (and takes it), or WAIT_POLL s.
            self.executor.spin_once(timeout_sec=WAIT_POLL)
            last = self.last_answer_at if self.last_answer_at is not None else since
            if time.monotonic() - max(last, since) > STALL_TIMEOUT:
                raise ReplayError(
                    f'no message on {self.pace_topic} for {STALL_TIMEOUT:g} s with '
                    f'{self.sent_per_topic[0] - self.answers} of {self.plan.primary.name} '
                    f'unanswered ({self.sent_per_topic[0]} sent, {self.answers} answers); '
                    'is the answering node running?')

    def publish_all(self, scale: float, progress) -> float:
        """Publish every message of the plan; return the wall time from the first to the last."""
        plan = self.plan
        publish = [publisher.publish for publisher in self.publishers]
        topic_index = plan.topic_index.tolist()
        # rclpy publishes ``bytes`` as a serialized message: one copy of each payload.
        buffer = memoryview(plan.buffer)
        offsets, lengths = plan.offset.tolist(), plan.length.tolist()
        paced = self.pace_topic is not None
        timed = scale > 0.0
        first_ns = int(plan.log_time[0]) if len(plan) else 0
        relative = ((plan.log_time - first_ns) / (1e9 * scale)).tolist() if timed else None
        sent_per_topic = self.sent_per_topic
        started = time.monotonic()
        for k in range(len(plan)):
            index = topic_index[k]
            if timed:
                delay = started + relative[k] - time.monotonic()
                if delay > 0.0:
                    time.sleep(delay)
            if paced and index == 0:
                self._pace()
            start = offsets[k]
            publish[index](bytes(buffer[start:start + lengths[k]]))
            sent_per_topic[index] += 1
            self.sent = k + 1
            progress.update(self.sent)
        return time.monotonic() - started

    def flush(self) -> None:
        """
        Wait until what was published has reached the subscribers, before the node goes.

        With pacing, the answers confirm the primary topic; every other publisher waits until
        its reliable subscribers have acknowledged everything (up to ``ACK_TIMEOUT`` s: an
        acknowledgement may wait for the writer's next heartbeat, 3 s in Fast DDS).
        """
        confirmed = set()
        if self.pace_topic is not None:
            deadline = time.monotonic() + ANSWER_TIMEOUT
            while self.answers < self.sent_per_topic[0] and time.monotonic() < deadline:
                self.executor.spin_once(timeout_sec=WAIT_POLL)
            if self.answers >= self.sent_per_topic[0]:
                confirmed.add(0)
        for index, publisher in enumerate(self.publishers):
            if index in confirmed or not self.sent_per_topic[index]:
                continue
            if not publisher.wait_for_all_acked(self.ack_timeout):
                self.unacked.append(self.plan.topics[index].name)

    def destroy(self) -> None:
        """Destroy the node and the executor."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown(timeout_sec=0.0)
