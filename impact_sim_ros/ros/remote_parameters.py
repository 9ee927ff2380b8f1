"""
Following another node's parameters: asked once through its service, then by its events.

The scene node takes the plant's physics and the controller's gains this way, so that V and
the set-point it shows are those of the loop, also after ``ros2 param set``.
"""

from typing import Callable, Dict, Sequence

from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

# How often the remote node is asked until it has answered once [s].
POLL_PERIOD = 0.5


class RemoteParameters:
    """
    The values of ``names`` on the node ``remote``, handed to ``take`` as they become known.

    Until the remote node answers a ``get_parameters`` request, it is asked every
    ``POLL_PERIOD`` s; from then on its ``/parameter_events`` (which ``events`` of the owner
    forwards, one subscription for all followers) say what changes. ``take`` gets a dict of the
    names that have a value, ``known`` tells whether the first answer came.
    """

    def __init__(self, node: Node, remote: str, names: Sequence[str],
                 take: Callable[[Dict[str, object]], None]):
        self.node = node
        self.remote = remote
        self.names = tuple(names)
        self.take = take
        self.known = False
        self.request = None
        self.client = AsyncParameterClient(node, remote)
        self.timer = node.create_timer(POLL_PERIOD, self._ask,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._ask()

    def _ask(self) -> None:
        if self.request is not None and not self.request.done():
            return
        if not self.client.services_are_ready():
            return
        self.request = self.client.get_parameters(list(self.names))
        self.request.add_done_callback(self._on_values)

    def _on_values(self, future) -> None:
        try:
            values = [parameter_value_to_python(value) for value in future.result().values]
        except Exception as error:  # noqa: B902 - asked again at the next poll
            self.node.get_logger().debug(f'{self.remote} parameters: {error}')
            return
        if len(values) != len(self.names) or self.known:
            return
        self.timer.cancel()  # from here on its parameter events say what changes
        self.known = True
        self.take(dict(zip(self.names, values)))

    def on_event(self, event: ParameterEvent) -> None:
        """Take the changes of ``event`` if it comes from the remote node."""
        if event.node != self.remote or not self.known:
            return
        changed = {parameter.name: parameter_value_to_python(parameter.value)
                   for parameter in (*event.new_parameters, *event.changed_parameters)
                   if parameter.name in self.names}
        if changed:
            self.take(changed)
