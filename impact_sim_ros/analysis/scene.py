"""
The live view's content for one state: the scene's shapes, the energy row, the frame clock.

ROS-free: ``impact_sim_ros.ros.scene_node`` turns the shapes into a ``MarkerArray`` and the row
into a ``Float64MultiArray`` (their layout is documented in ``impact_sim_ros.contract``), and a
test checks the geometry without rclpy. V and its dissipation terms are those of
``impact_sim_ros.model.lyapunov``, the contact condition that of ``model.dynamics``.
"""

import math
from typing import NamedTuple, Optional, Tuple

from impact_sim_ros.contract import ENERGY_FIELDS, MARKER_NAMESPACES
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.dynamics import contact_state
from impact_sim_ros.model.lyapunov import dissipation, Equilibrium, lyapunov
from impact_sim_ros.model.params import ControllerGains, PlantParams

# Sizes [m]: bodies a few centimetres across, beside the 0.1 m the presets start apart.
MANIPULATOR_SIZE = (0.05, 0.05, 0.05)
WALL_SIZE = (0.1, 0.3, 0.3)
PLATE_SIZE = (0.002, 0.4, 0.4)
# The arrow: shaft diameter, head diameter, head length [m] (Marker ARROW with points).
ARROW_SIZE = (0.01, 0.02, 0.02)
COLORS = {
    'manipulator': (0.12, 0.47, 0.71, 1.0),
    'wall': (1.0, 0.5, 0.05, 1.0),
    'wall_rest': (0.5, 0.5, 0.5, 0.35),
    'set_point': (0.17, 0.63, 0.17, 0.6),
    'contact_force': (0.84, 0.15, 0.16, 1.0),
}
NS_PER_S = 1_000_000_000


class Shape(NamedTuple):
    """
    One body of the scene, as a Marker draws it.

    Attributes
    ----------
    ns : str
        The marker namespace (``contract.MARKER_NAMESPACES``).
    kind : str
        ``'cube'`` (``center`` and ``size`` apply) or ``'arrow'`` (``points`` and ``size``:
        shaft diameter, head diameter, head length).
    center, size : tuple of float
        [m] in the frame ``world``.
    color : tuple of float
        r, g, b, a in [0, 1].
    points : tuple or None
        The arrow's start and end (x, y, z) [m].
    shown : bool
        False: the marker is deleted (the arrow while fw = 0).

    """

    ns: str
    kind: str
    center: Tuple[float, float, float]
    size: Tuple[float, float, float]
    color: Tuple[float, float, float, float]
    points: Optional[tuple] = None
    shown: bool = True


def _cube(ns: str, center_x: float, size) -> Shape:
    return Shape(ns, 'cube', (center_x, 0.0, 0.0), size, COLORS[ns])


def scene_shapes(x1: float, x2: float, fw: float, xd: float,
                 force_scale: float) -> Tuple[Shape, ...]:
    """
    Return the shapes of one state, in the order of ``contract.MARKER_NAMESPACES``.

    The manipulator's +x face is at x1, the wall's -x face at x2 (they overlap by the
    penetration u = x1 - x2 in contact); the plates mark x = 0 (the wall at rest) and x = xd;
    the arrow starts at (x2, 0, 0) and is ``force_scale * fw`` long along +x (the force on the
    wall), deleted while fw = 0.
    """
    length = force_scale * fw
    shapes = (
        _cube('manipulator', x1 - 0.5 * MANIPULATOR_SIZE[0], MANIPULATOR_SIZE),
        _cube('wall', x2 + 0.5 * WALL_SIZE[0], WALL_SIZE),
        _cube('wall_rest', 0.0, PLATE_SIZE),
        _cube('set_point', xd, PLATE_SIZE),
        Shape('contact_force', 'arrow', (x2, 0.0, 0.0), ARROW_SIZE, COLORS['contact_force'],
              points=((x2, 0.0, 0.0), (x2 + length, 0.0, 0.0)), shown=fw > 0.0),
    )
    assert tuple(shape.ns for shape in shapes) == MARKER_NAMESPACES
    return shapes


def energy_row(stamp_ns: int, x, fw: float, plant: PlantParams, gains: ControllerGains,
               rest: Optional[Equilibrium] = None) -> Tuple[float, ...]:
    """
    Return the energy message's values of one state, in the order of ``ENERGY_FIELDS``.

    Parameters
    ----------
    stamp_ns : int
        The state's stamp [ns].
    x : sequence of float
        (x1, x1', x2, x2') [m, m/s].
    fw : float
        The state's contact force [N], as the plant published it.
    plant, gains : PlantParams, ControllerGains
        For V, its dissipation terms and the contact condition (7).
    rest : Equilibrium, optional
        ``lyapunov.equilibrium(plant, gains)``, computed when omitted.

    """
    x1, v1, x2, v2 = (float(value) for value in x)
    contact = bool(contact_state(x1, v1, x2, v2, plant.p))
    value = float(lyapunov(x1, v1, x2, v2, contact, plant, gains, rest))
    terms = dissipation(v1, v2, x1 - x2, v1 - v2, fw, contact, plant, gains)
    parts = (float(terms.damping_manipulator), float(terms.damping_wall),
             float(terms.contact_loss), float(terms.impact_control))
    # V >= 0; a rounding error below 0 or V = 0 at rest has no logarithm: -inf.
    log_value = math.log10(value) if value > 0.0 else -math.inf
    row = (stamp_ns / NS_PER_S, value, log_value, *parts, 0.0 - sum(parts), float(contact),
           float(fw))
    assert len(row) == len(ENERGY_FIELDS)
    return row


class FrameClock:
    """
    Which states are shown at a display rate counted in simulation time (the states' stamps).

    A state is shown when it is the first one whose stamp reaches the next multiple of
    1/rate: frame k is the first state with ``stamp >= k / rate``. The stamps decide, not the
    arrival, so a lockstep run shows the same states however fast it runs, and a realtime run
    shows them at the rate in wall time. A stamp before the last one shown (the plant was
    reset) starts the count again.
    """

    def __init__(self, rate: float):
        self.rate = self._checked(rate)
        self.last_ns: Optional[int] = None
        self.last_frame = -1

    @staticmethod
    def _checked(rate: float) -> float:
        if not (isinstance(rate, float) and math.isfinite(rate) and rate > 0.0):
            raise ParameterError(f'display_rate = {rate!r} must be > 0')
        return rate

    def frame(self, stamp_ns: int) -> int:
        """Return the index of the frame interval that ``stamp_ns`` lies in."""
        return int(stamp_ns * self.rate // NS_PER_S)

    def set_rate(self, rate: float) -> None:
        """Count in frames of ``rate`` from the last state shown on."""
        self.rate = self._checked(rate)
        if self.last_ns is not None:
            self.last_frame = self.frame(self.last_ns)

    def due(self, stamp_ns: int) -> bool:
        """Return whether the state stamped ``stamp_ns`` is shown (and note it if so)."""
        if self.last_ns is not None and stamp_ns < self.last_ns:
            self.last_frame = -1  # a reset: time starts again
        frame = self.frame(stamp_ns)
        if frame <= self.last_frame:
            return False
        self.last_frame = frame
        self.last_ns = stamp_ns
        return True
