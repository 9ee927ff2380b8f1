"""
What every node of the package does the same way: its entry point, diagnostics, polled topics.

``spin_node`` is the Jazzy idiom around ``rclpy.spin``: a ``ValueError`` raised while the node
is built (a parameter that breaks its rule) ends the process with one line and exit code 1;
Ctrl-C and an external shutdown end it quietly; the node is destroyed and rclpy shut down in
every case.
"""

import math
import sys
import threading
import time
from typing import Callable, Dict

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def spin_node(factory: Callable[[], Node], name: str, args=None) -> int:
    """Build the node with ``factory``, spin it until shutdown and return the exit code."""
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        rclpy.spin(node)
    except ValueError as error:
        print(f'{name}: error: {error}', file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def diagnostics(node: Node, level: bytes, message: str,
                figures: Dict[str, object]) -> DiagnosticArray:
    """Return a one-status DiagnosticArray named after ``node`` with ``figures`` as values."""
    status = DiagnosticStatus(level=level, name=f'{node.get_name()}: loop', message=message,
                              hardware_id='impact_sim_ros')
    status.values = [KeyValue(key=key, value=str(value)) for key, value in figures.items()]
    array = DiagnosticArray()
    array.header.stamp = node.get_clock().now().to_msg()
    array.status = [status]
    return array


class PolledGroup(CallbackGroup):
    """
    A callback group the executor never waits on: its subscriptions are polled instead.

    rclpy's executor takes one message per wait of its whole wait set, far more work than
    the message itself; a subscription in this group is read by its owner in a row with the
    executor's own call, ``Subscription.handle.take_message``.
    """

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


class LoopThread(threading.Thread):
    """A loop of the plant outside the executor: stoppable, and it outlives its errors."""

    def __init__(self, name: str):
        super().__init__(name=name, daemon=True)
        self.stopping = threading.Event()
        self.reported_at = -math.inf

    def report(self, what: str, error: Exception) -> None:
        """Print an error of the loop on stderr, at most one line a second."""
        now = time.monotonic()
        if now - self.reported_at >= 1.0:
            self.reported_at = now
            print(f'plant: error {what}: {type(error).__name__}: {error}', file=sys.stderr,
                  flush=True)

    def stop(self) -> None:
        self.stopping.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=1.0)
