"""
The console entry points of the nodes: plant, controller, recorder, scene and bridge.

A node takes a second or so to import rclpy, NumPy and the core, and to build itself. A Ctrl-C
or SIGTERM in that time (a launch stopped at once, a test's stop at a random moment) must end
it as quietly as one that comes later: exit 0, no traceback. So the entry point first makes
both signals only noted (``stop_requested``), imports the node's module and returns 0 if one
came. Raising from the handler instead surfaced inside the import machinery (an "Exception
ignored" on stderr, or an ImportError of a C extension). The node looks again at the moments
that matter: ``spin_node`` before and after ``rclpy.init`` (whose handlers, once installed,
shut the context down), the recorder once its own handlers are installed. Once the node's
``main`` has returned, both signals are ignored: the interpreter, finalizing, would otherwise
give them their default action back, and a second Ctrl-C (``ros2 launch`` forwards one after
the terminal's) would kill a node that was exiting 0.
"""

import importlib
import sys

from impact_sim_ros import signals

_stop = signals.StopSignals()


def stop_requested() -> bool:
    """Return whether SIGINT or SIGTERM came while the entry point's handlers were in place."""
    return _stop.requested


def _run(module: str) -> int:
    _stop.install()
    try:
        main = importlib.import_module(module).main
        if _stop.requested:
            return 0
        return main()
    finally:
        # Ctrl-C under ros2 launch is two signals, the terminal's and the one launch forwards:
        # the second must not kill an interpreter that is exiting 0 (signals.ignore).
        signals.ignore()


def bridge() -> int:
    """Run the Foxglove bridge node."""
    return _run('impact_sim_ros.ros.bridge_node')


def plant() -> int:
    """Run the plant node."""
    return _run('impact_sim_ros.ros.plant_node')


def controller() -> int:
    """Run the controller node."""
    return _run('impact_sim_ros.ros.controller_node')


def recorder() -> int:
    """Run the recorder node."""
    return _run('impact_sim_ros.ros.recorder_node')


def scene() -> int:
    """Run the scene node (the live view's markers and energy)."""
    return _run('impact_sim_ros.ros.scene_node')


if __name__ == '__main__':
    sys.exit(_run(sys.argv.pop(1)))
