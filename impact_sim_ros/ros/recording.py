"""
The recorder's parts that are not the node itself.

The writer thread, the remote parameter fetch, and a publisher's QoS and a parameter value as
rosbag2 writes them.
"""

import json
import queue
import threading
import time
from typing import Dict, List, Optional

from impact_sim_ros.bag.writer import McapRecording, qos_profile
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy

REQUEST_RESEND = 2.0


def qos_of(info) -> Dict[str, object]:
    """Return a publisher's offered QoS (TopicEndpointInfo) in rosbag2's form."""
    qos = info.qos_profile

    def name(enum, value) -> str:
        try:
            return enum(value).name.lower()
        except ValueError:
            return 'unknown'

    return qos_profile(
        history=name(HistoryPolicy, qos.history), depth=qos.depth,
        reliability=name(ReliabilityPolicy, qos.reliability),
        durability=name(DurabilityPolicy, qos.durability),
        deadline_ns=qos.deadline.nanoseconds, lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=name(LivelinessPolicy, qos.liveliness),
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions)


def parameter_text(value) -> str:
    """Return a parameter value as the metadata record holds it (floats as repr)."""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (bytes, bytearray)):
        return json.dumps(list(value))
    if isinstance(value, (list, tuple)):
        return json.dumps(list(value))  # floats in their shortest exact form, as repr
    return str(value)


class ChunkWriter(threading.Thread):
    """The writer thread: topics and batches from a queue into the recording, in order."""

    def __init__(self, recording: McapRecording, lock: threading.Lock):
        super().__init__(name='recorder-writer', daemon=True)
        self.recording = recording
        self.lock = lock
        self.items: 'queue.Queue' = queue.Queue()
        self.error: Optional[str] = None
        self.busy_s = 0.0

    def run(self):
        while True:
            item = self.items.get()
            if item is None:
                return
            if self.error is not None:
                continue
            started = time.perf_counter()
            try:
                with self.lock:
                    if item[0] == 'topic':
                        self.recording.add_topic(*item[1:])
                    else:
                        self.recording.write(item[1])
                        self.recording.flush()
            except Exception as error:  # disk full, a vanished folder, a missing .msg file
                self.error = f'{type(error).__name__}: {getattr(error, "strerror", None) or error}'
            self.busy_s += time.perf_counter() - started

    def stop(self) -> None:
        """Write what is queued, then end the thread."""
        self.items.put(None)
        self.join()


class ParameterFetch:
    """The full parameter set of one node through its services (resent when unanswered)."""

    def __init__(self, node: Node, remote: str, prefix: str):
        from rcl_interfaces.srv import GetParameters, ListParameters
        self.remote = remote.rstrip('/') or remote
        self.prefix = prefix
        self.list_client = node.create_client(ListParameters, f'{self.remote}/list_parameters')
        self.get_client = node.create_client(GetParameters, f'{self.remote}/get_parameters')
        self._list_request = ListParameters.Request()
        self._get_request = GetParameters.Request
        self.names: Optional[List[str]] = None
        self.values: Optional[Dict[str, str]] = None
        self.futures: list = []
        self.sent_at = 0.0

    def poll(self) -> bool:
        """Advance; return True once the values are there."""
        if self.values is not None:
            return True
        done = [future for future in self.futures if future.done() and future.result()]
        if done:
            response = done[0].result()
            self.futures = []
            if self.names is None:
                self.names = sorted(response.result.names)
            else:
                self.values = {f'{self.prefix}.{name}': parameter_text(
                    parameter_value_to_python(value))
                    for name, value in zip(self.names, response.values)}
                return True
        client = self.list_client if self.names is None else self.get_client
        if not client.service_is_ready():
            return False
        now = time.monotonic()
        if not self.futures or now - self.sent_at > REQUEST_RESEND:
            request = (self._list_request if self.names is None
                       else self._get_request(names=self.names))
            self.futures.append(client.call_async(request))
            self.sent_at = now
        return False

    @property
    def waiting_for(self) -> str:
        """Say what is awaited."""
        service = 'list_parameters' if self.names is None else 'get_parameters'
        return f'{self.remote}/{service}'
