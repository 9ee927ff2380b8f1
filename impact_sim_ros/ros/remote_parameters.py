"""
Following another node's parameters: asked once through its service, then by its events.

The controller takes the plant's k1 and c1 this way (for its stability check), the scene node
the plant's physics and the controller's gains (for V and the set-point it shows): the values
of the loop, also after ``ros2 param set``.
"""

from typing import Callable, Dict, Sequence

from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python

# How often the remote node is asked until it has answered once [s].
POLL_PERIOD = 0.5


class RemoteParameters:
    """
    The values of ``names`` on the node ``remote``, handed to ``take`` as they become known.

    Until the remote node answers a ``get_parameters`` request, it is asked every
    ``POLL_PERIOD`` s; its ``/parameter_events``, which the owner hands to ``on_event`` (one
    subscription for all it follows), say what changes. ``take`` gets a dict of the names with
    their new values; ``known`` tells whether the first answer came.
    """

    def __init__(self, node: Node, remote: str, names: Sequence[str],
                 take: Callable[[Dict[str, object]], None]):
        self.node = node
        self.remote = remote
        self.names = tuple(names)
        self.take = take
        self.known = False
        self.request = None
        # One client, gone with the timer once answered: every entity stays in the executor's
        # wait set, and each costs the node's thread at every wake.
        self.client = node.create_client(GetParameters, f'{remote.rstrip("/")}/get_parameters')
        self.timer = node.create_timer(POLL_PERIOD, self._ask,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _ask(self) -> None:
        if self.request is not None and not self.request.done():
            return
        if not self.client.service_is_ready():
            return
        self.request = self.client.call_async(GetParameters.Request(names=list(self.names)))
        self.request.add_done_callback(self._on_values)

    def _on_values(self, future) -> None:
        try:
            values = [parameter_value_to_python(value) for value in future.result().values]
        except Exception as error:  # noqa: B902 - asked again at the next poll
            self.node.get_logger().debug(f'{self.remote} parameters: {error}')
            return
        if len(values) != len(self.names) or self.known:
            return
        # From here on its parameter events say what changes.
        self.node.destroy_timer(self.timer)
        self.node.destroy_client(self.client)
        self.known = True
        self.take(dict(zip(self.names, values)))

    def on_event(self, event: ParameterEvent) -> None:
        """Take the changes of ``event`` if it comes from the remote node."""
        if event.node != self.remote:
            return
        changed = {parameter.name: parameter_value_to_python(parameter.value)
                   for parameter in (*event.new_parameters, *event.changed_parameters)
                   if parameter.name in self.names}
        if changed:
            self.take(changed)
