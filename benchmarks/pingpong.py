"""
The baseline of bench_ros.py: a bare rclpy ping-pong of the loop's two message types.

Two processes, as the plant and the controller of a lockstep loop but without their work::

    python benchmarks/pingpong.py pong
    python benchmarks/pingpong.py ping [--duration S] [--warmup S]

``ping`` publishes a sensor_msgs/JointState filled like a plant state (2 names, positions,
velocities, efforts, the stamp), built anew for each message as the plant node builds it;
``pong`` answers each with a geometry_msgs/WrenchStamped carrying its stamp, and ``ping`` sends
the next state when that answer arrives. Both use the loop's QoS (``LOOP_QOS``) and
``rclpy.spin`` with the default SingleThreadedExecutor, in default nodes (with the parameter
services every rclpy node has, as the plant and the controller). ``ping`` waits for the matched
endpoints, runs ``--warmup`` s untimed (re-sending a state whose answer got lost to discovery),
then ``--duration`` s timed, prints one JSON line with the round trips and their latencies
(each one too, in us) and the CPU time of both processes over the timed part (pong's read
from /proc, given ``--pong-pid``) and exits; ``pong`` runs until SIGINT.
"""

import argparse
import json
import sys
import time
from typing import Optional, Tuple

from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from impact_sim_ros.contract import JOINT_NAMES
from impact_sim_ros.orchestration.processes import cpu_seconds
from impact_sim_ros.ros.messages import LOOP_QOS
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState

PING_TOPIC = '/bench_pingpong/state'
PONG_TOPIC = '/bench_pingpong/command'
FRAME = 'world'
PERIOD_NS = 1_000_000  # the stamps of a 1 kHz plant
RESEND_PERIOD = 0.2
MATCH_TIMEOUT = 30.0


class Finished(Exception):
    """Raised in a callback to leave ``rclpy.spin`` once the timed part is over."""


class Ping(Node):
    """Send a state, wait for its answer, send the next; time the round trips."""

    def __init__(self, duration: float, warmup: float, peer_pid: Optional[int] = None):
        super().__init__('bench_ping')
        self.duration = duration
        self.warmup = warmup
        self.publisher = self.create_publisher(JointState, PING_TOPIC, LOOP_QOS)
        self.subscription = self.create_subscription(
            WrenchStamped, PONG_TOPIC, self._on_answer, LOOP_QOS)
        self.sequence = 0
        self.sent_at = 0
        self.warmup_end = None
        self.timed_start = None
        self.peer_pid = peer_pid
        self.cpu_start = (0.0, 0.0)
        self.cpu_end = (0.0, 0.0)
        self.latencies_ns = []
        self.last_answer_at = 0
        self.resend_timer = None

    def matched(self) -> bool:
        return (self.publisher.get_subscription_count() >= 1
                and self.subscription.get_publisher_count() >= 1)

    def start(self) -> None:
        # Until the first answer (pong's writer may not have matched our reader yet), re-send.
        self.resend_timer = self.create_timer(RESEND_PERIOD, self._send)
        self._send()

    def _send(self) -> None:
        message = JointState()
        stamp_ns = self.sequence * PERIOD_NS
        message.header.stamp = Time(sec=stamp_ns // 1_000_000_000,
                                    nanosec=stamp_ns % 1_000_000_000)
        message.header.frame_id = FRAME
        message.name = list(JOINT_NAMES)
        x = 1e-3 * (self.sequence % 1000)
        message.position = [x - 0.1, 0.5 * x]
        message.velocity = [x, -x]
        message.effort = [-x, x]
        self.sent_at = time.perf_counter_ns()
        self.publisher.publish(message)

    def _on_answer(self, message: WrenchStamped) -> None:
        now = time.perf_counter_ns()
        stamp = message.header.stamp
        if stamp.sec * 1_000_000_000 + stamp.nanosec != self.sequence * PERIOD_NS:
            return  # the answer to a re-sent state
        if self.resend_timer is not None:
            self.destroy_timer(self.resend_timer)
            self.resend_timer = None
            self.warmup_end = now + int(self.warmup * 1e9)
        if self.timed_start is not None:
            self.latencies_ns.append(now - self.sent_at)
            self.last_answer_at = now
            if now - self.timed_start >= self.duration * 1e9:
                self.cpu_end = self._cpu()
                raise Finished()
        elif now >= self.warmup_end:
            self.timed_start = now
            self.cpu_start = self._cpu()
        self.sequence += 1
        self._send()

    def _cpu(self) -> Tuple[float, float]:
        """Return the CPU time [s] of this process and of the peer (nan if unknown)."""
        return time.process_time(), cpu_seconds(self.peer_pid)

    def result(self) -> dict:
        latencies = sorted(self.latencies_ns)
        count = len(latencies)

        def quantile(q):
            return latencies[min(count - 1, int(q * count))] * 1e-6

        elapsed = (self.last_answer_at - self.timed_start) * 1e-9
        return {'round_trips': count, 'elapsed_s': elapsed,
                'round_trips_per_s': count / elapsed,
                'latency_p50_ms': quantile(0.5), 'latency_p99_ms': quantile(0.99),
                'latency_max_ms': latencies[-1] * 1e-6,
                'latency_mean_ms': sum(latencies) / count * 1e-6,
                'ping_cpu_s': self.cpu_end[0] - self.cpu_start[0],
                'pong_cpu_s': self.cpu_end[1] - self.cpu_start[1],
                'latencies_us': [round(value * 1e-3, 1) for value in self.latencies_ns]}


class Pong(Node):
    """Answer each state with a command stamped like it, as the controller node does."""

    def __init__(self):
        super().__init__('bench_pong')
        self.publisher = self.create_publisher(WrenchStamped, PONG_TOPIC, LOOP_QOS)
        self.create_subscription(JointState, PING_TOPIC, self._on_state, LOOP_QOS)

    def _on_state(self, message: JointState) -> None:
        answer = WrenchStamped()
        stamp = message.header.stamp
        answer.header.stamp = Time(sec=stamp.sec, nanosec=stamp.nanosec)
        answer.header.frame_id = FRAME
        answer.wrench.force.x = -15.0 * message.position[0] - 3.0 * message.velocity[0]
        self.publisher.publish(answer)


def _ping(args) -> int:
    node = Ping(args.duration, args.warmup, args.pong_pid)
    deadline = time.monotonic() + MATCH_TIMEOUT
    while not node.matched():
        if time.monotonic() > deadline:
            print(f'ping: pong not matched after {MATCH_TIMEOUT:g} s', file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.02)
    node.start()
    try:
        rclpy.spin(node)
    except Finished:
        pass
    print(json.dumps(node.result()), flush=True)
    node.destroy_node()
    return 0


def _pong(args) -> int:
    node = Pong()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    node.destroy_node()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('mode', choices=('ping', 'pong'))
    parser.add_argument('--duration', type=float, default=10.0, help='timed part [s]')
    parser.add_argument('--warmup', type=float, default=1.0, help='untimed part [s]')
    parser.add_argument('--pong-pid', type=int, help="pong's process id, to report its CPU time")
    args = parser.parse_args(argv)
    rclpy.init()
    try:
        return _ping(args) if args.mode == 'ping' else _pong(args)
    finally:
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
