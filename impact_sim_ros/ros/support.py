"""
What every node of the package does the same way: its entry point, diagnostics, polled topics.

``spin_node`` is the Jazzy idiom around ``rclpy.spin``: an ``ImpactSimError`` raised while the
node is built (a parameter that breaks its rule) ends the process with one line and exit code 1
(any other exception is a bug, and stays a traceback);
Ctrl-C and an external shutdown end it quietly, also when they cut a callback short (its
publisher's context is gone); the node is destroyed and rclpy shut down in every case.
"""

import ctypes
import gc
import math
import os
import sys
import threading
import time
from typing import Callable, Dict, List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from impact_sim_ros.errors import ImpactSimError
from impact_sim_ros.ros.entry import stop_requested
import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

# mlockall(2) flags (Linux): the pages mapped now, and those mapped later.
_MCL_CURRENT = 1
_MCL_FUTURE = 2
# A loop thread waiting on a subscription looks at its stop flag this often [ns].
WAIT_SLICE_NS = 100_000_000


def spin_node(factory: Callable[[], Node], name: str, args=None) -> int:
    """Build the node with ``factory``, spin it until shutdown and return the exit code."""
    node = None
    if stop_requested():
        return 0
    try:
        rclpy.init(args=args)
        if stop_requested():
            return 0  # before rclpy's handlers were in place
        node = factory()
        # What start-up built stays: the collector's full passes then skip it, which keeps
        # them short if one comes in a tick.
        gc.freeze()
        if rclpy.ok():
            # (rclpy.spin's executor, built on a context shut down already, fails in
            # __init__ and then again in __del__, on stderr.)
            rclpy.spin(node)
    except ImpactSimError as error:
        print(f'{name}: error: {error}', file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: B902 - re-raised unless the shutdown caused it
        if rclpy.ok():
            raise
        # Ctrl-C or SIGTERM shut the context down while the node was being built or a
        # callback was publishing: that error is the shutdown, not a failure.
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


def fifo_scheduling(priority: int) -> Optional[str]:
    """
    Ask for SCHED_FIFO at ``priority`` for the calling thread; return why not, or None.

    A ROS 2 realtime loop runs so: a FIFO thread is not preempted by the ordinary processes
    beside it. Nothing is asked for ``priority`` 0.
    """
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return (f'SCHED_FIFO priority {priority}: {error.strerror or error} (needs root, '
                'CAP_SYS_NICE or an rtprio limit: ulimit -r)')
    return None


def lock_memory() -> Optional[str]:
    """
    Lock the process's pages, present and future, in memory; return why not, or None.

    Call it once start-up has loaded what the loop uses: locking faults every mapped page in
    (some 0.1-0.6 s), which must not happen in the first ticks.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return (f'locking memory: {os.strerror(ctypes.get_errno())} (needs CAP_IPC_LOCK or a '
                'memlock limit: ulimit -l)')
    return None


class LoopThread(threading.Thread):
    """
    A loop of a node outside the executor: stoppable, and it outlives its errors.

    ``loop`` is the body. With ``priority`` > 0 the thread makes sure that it runs with
    SCHED_FIFO at that priority (``fifo_scheduling``; ``prepare_realtime`` normally gave it to
    the whole process already) and logs one warning if that is refused. Errors after
    the node's context was shut down (Ctrl-C, SIGTERM: another thread may be publishing at
    that moment) are not errors of the loop and are not reported.
    """

    def __init__(self, name: str, node: Node, priority: int = 0):
        super().__init__(name=name, daemon=True)
        self.node_name = node.get_name()
        self.logger = node.get_logger()
        self.context = node.context
        self.priority = priority
        self.stopping = threading.Event()
        self.reported_at = -math.inf

    def run(self) -> None:
        refused = fifo_scheduling(self.priority)
        if refused:
            self.logger.warn(f'realtime_priority {self.priority} not granted, {self.name} runs '
                             f'with normal scheduling: {refused}')
        self.loop()

    def loop(self) -> None:
        raise NotImplementedError

    def running(self) -> bool:
        """Return whether the loop should go on: not stopped, and the context not shut down."""
        return not self.stopping.is_set() and self.context.ok()

    def report(self, what: str, error: Exception) -> None:
        """Print an error of the loop on stderr, at most one line a second."""
        if not self.running():
            return
        now = time.monotonic()
        if now - self.reported_at >= 1.0:
            self.reported_at = now
            print(f'{self.node_name}: error {what}: {type(error).__name__}: {error}',
                  file=sys.stderr, flush=True)

    def stop(self) -> None:
        self.stopping.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=1.0)


def take_waiting(subscription, limit: Optional[int] = None) -> List[tuple]:
    """
    Take every message queued on a polled ``subscription``; return (message, info), oldest first.

    The executor's own call (``take_message``), in a row, without a wait per message; at most
    ``limit`` messages when given (a stream that arrives as fast as it is taken must not hold
    the caller forever).
    """
    taken = []
    handle = subscription.handle
    with handle:
        while limit is None or len(taken) < limit:
            message = handle.take_message(subscription.msg_type, subscription.raw)
            if message is None:
                break
            taken.append(message)
    return taken


class SubscriptionWaiter(LoopThread):
    """
    Wait on one subscription alone, outside the executor, and hand over what is waiting.

    Each wake takes every message queued (``take_message`` until it has none) and calls
    ``handle`` with that list, oldest first: the owner decides whether to use each (the
    lockstep plant) or only the newest (the controller). The executor's wait over a node's
    services, timers and event handlers costs several times the work of one message.
    """

    def __init__(self, name: str, node: Node, subscription, handle, priority: int = 0):
        super().__init__(name, node, priority)
        self.subscription = subscription
        self.handle = handle
        self.wait_set = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)

    def loop(self) -> None:
        subscription = self.subscription
        wait_set = self.wait_set
        while self.running():
            try:
                handle = subscription.handle
                with handle:
                    wait_set.clear_entities()
                    wait_set.add_subscription(handle)
                    wait_set.wait(WAIT_SLICE_NS)
                    if not wait_set.get_ready_entities('subscription'):
                        continue
                taken = [message for message, _ in take_waiting(subscription)]
                if taken:
                    self.handle(taken)
            except InvalidHandle:
                return  # the node is being destroyed
            except Exception as error:  # noqa: B902 - the loop must outlive one bad message
                self.report(f'taking from {subscription.topic_name}', error)


def prepare_realtime(node: Node, priority: int) -> int:
    """
    With ``priority`` > 0, run the whole node as ``chrt -f PRIORITY`` would, memory locked.

    Every thread of the process so far (the executor's, and the middleware's receive and event
    threads, which wake the loop thread when a message comes) gets SCHED_FIFO at
    ``priority``, and so do the threads started later, which inherit it. A FIFO loop thread
    alone is not enough beside a busy process: the middleware thread that hands it a message
    waits behind that process (a command delay p99 of 9 ms instead of 1-2). Anything refused
    is one warning, and the node runs on with normal scheduling there. Return the priority
    granted (0 if SCHED_FIFO was refused), for the loop thread.
    """
    if priority <= 0:
        return 0
    fifo = _fifo_all_threads(priority)
    refused = [reason for reason in (fifo, lock_memory()) if reason]
    if refused:
        node.get_logger().warn(f'realtime_priority {priority} not fully granted, running with '
                               f'what was: {"; ".join(refused)}')
    else:
        node.get_logger().info(f'realtime_priority {priority}: SCHED_FIFO for every thread, '
                               'memory locked')
    return 0 if fifo else priority


def _fifo_all_threads(priority: int) -> Optional[str]:
    refused = _schedule_all_threads(os.SCHED_FIFO, priority)
    if refused:
        return (f'SCHED_FIFO priority {priority}: {refused} (needs root, CAP_SYS_NICE or an '
                'rtprio limit: ulimit -r)')
    return None


def idle_scheduling() -> Optional[str]:
    """
    Run every thread of the process with SCHED_IDLE, as ``chrt -i -a`` would; return why not.

    A viewer of the loop (the scene node, the bridge) takes so only the CPU that no ordinary
    thread wants. Nice 10 was not enough beside a realtime loop of normal scheduling: a nice
    thread that runs keeps its slice, and the plant's timer thread waits behind it
    (``benchmarks/bench_view.py``), while any ordinary thread that wakes preempts an idle
    one at once. The threads started later inherit it from their creator.
    """
    refused = _schedule_all_threads(os.SCHED_IDLE, 0)
    return f'SCHED_IDLE: {refused}' if refused else None


def _schedule_all_threads(policy: int, priority: int) -> Optional[str]:
    """Give every thread of the process ``policy`` at ``priority``; return why not, or None."""
    try:
        threads = [int(name) for name in os.listdir('/proc/self/task')]
    except OSError:
        threads = [0]
    for thread in threads:
        try:
            os.sched_setscheduler(thread, policy, os.sched_param(priority))
        except ProcessLookupError:
            pass  # the thread ended meanwhile
        except OSError as error:
            return str(error.strerror or error)
    return None
