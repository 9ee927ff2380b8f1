"""
Typed, validated parameters of the manipulator-wall model (MODEL.md, Table 1).

Every constructor checks its fields and raises ``ValueError`` naming the field, the value it got
and the rule it broke, so a bad parameter file or ROS parameter never reaches the integrator.
"""

from dataclasses import asdict, dataclass, fields, replace
import math
from typing import Dict, List, Mapping

from impact_sim_ros.errors import ParameterError


def require_real(name: str, value) -> float:
    """Return ``value`` as a finite float or raise ``ValueError`` naming ``name``."""
    # bool is an int subclass; True as a spring constant is a typo, not a number.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(
            f'{name} = {value!r} must be a real number, got {type(value).__name__}')
    result = float(value)
    if not math.isfinite(result):
        raise ParameterError(f'{name} = {value!r} must be finite')
    return result


def _check(name: str, value: float, rule: str) -> None:
    ok = {'> 0': value > 0.0, '>= 0': value >= 0.0, 'finite': True}[rule]
    if not ok:
        raise ParameterError(f'{name} = {value!r} must be {rule}')


class _Validated:
    """Mixin: coerce every field to float and check the rules in ``_RULES``."""

    _RULES: Dict[str, str] = {}

    def __post_init__(self):
        for field in fields(self):
            value = require_real(field.name, getattr(self, field.name))
            _check(field.name, value, self._RULES.get(field.name, 'finite'))
            object.__setattr__(self, field.name, value)

    @classmethod
    def names(cls) -> List[str]:
        return [field.name for field in fields(cls)]

    @classmethod
    def from_mapping(cls, values: Mapping[str, object], *, where: str = ''):
        """
        Build from a mapping that must hold exactly this class's fields.

        Unknown or missing keys raise ``ValueError`` (naming ``where``, e.g. a file section).
        """
        prefix = f'{where}: ' if where else ''
        unknown = sorted(set(values) - set(cls.names()))
        if unknown:
            raise ParameterError(
                f'{prefix}unknown parameter(s) {", ".join(unknown)}; '
                f'expected {", ".join(cls.names())}')
        missing = [name for name in cls.names() if name not in values]
        if missing:
            raise ParameterError(f'{prefix}missing parameter(s) {", ".join(missing)}')
        try:
            return cls(**{name: values[name] for name in cls.names()})
        except ValueError as error:
            raise ParameterError(f'{prefix}{error}') from None

    def to_dict(self) -> Dict[str, float]:
        return asdict(self)

    def replace(self, **changes):
        """Return a copy with ``changes`` applied and validated."""
        return replace(self, **changes)


@dataclass(frozen=True)
class PlantParams(_Validated):
    """
    Manipulator (1) and wall (2) with the Hertz contact law (4), (6).

    Parameters
    ----------
    m1, m2 : float
        Masses of the manipulator and of the wall's equivalent body [kg], > 0.
    k1, k2 : float
        Spring constants [N/m], >= 0.
    c1, c2 : float
        Viscous damping [N s/m], >= 0.
    H : float
        Hertz coefficient [N/m^1.5], > 0.
    p : float
        Energy-loss parameter of the contact [s/m], >= 0.

    """

    m1: float
    k1: float
    c1: float
    m2: float
    k2: float
    c2: float
    H: float
    p: float

    _RULES = {'m1': '> 0', 'm2': '> 0', 'k1': '>= 0', 'k2': '>= 0', 'c1': '>= 0',
              'c2': '>= 0', 'H': '> 0', 'p': '>= 0'}


@dataclass(frozen=True)
class ControllerGains(_Validated):
    """
    Gains of the control law (3): f = -Kp (x1 - xd) - Kv x1' - Kf fw x1'.

    Parameters
    ----------
    Kp : float
        Position gain [N/m].
    Kv : float
        Velocity gain [N s/m].
    Kf : float
        Impact (force-velocity) gain [s/m].
    xd : float
        Position set-point [m]; 0 is the paper's "touch the wall with zero force".

    """

    Kp: float
    Kv: float
    Kf: float
    xd: float = 0.0


@dataclass(frozen=True)
class InitialState(_Validated):
    """Initial state (x1, x1', x2, x2') [m, m/s, m, m/s]."""

    x1: float
    v1: float
    x2: float
    v2: float

    def as_tuple(self):
        return (self.x1, self.v1, self.x2, self.v2)


@dataclass(frozen=True)
class StabilityCondition:
    """One of the paper's sufficient conditions for V' <= 0."""

    expression: str
    value: float
    holds: bool
    equation: str


def stability_conditions(plant: PlantParams, gains: ControllerGains) -> List[StabilityCondition]:
    """
    State which of the paper's conditions (13), (15), (18) hold.

    p >= 0 (22) is enforced by ``PlantParams`` itself, so it always holds here.
    """
    stiffness = plant.k1 + gains.Kp
    damping = plant.c1 + gains.Kv
    return [
        StabilityCondition('k1 + Kp > 0', stiffness, stiffness > 0.0, '(13)'),
        StabilityCondition('c1 + Kv >= 0', damping, damping >= 0.0, '(15)'),
        StabilityCondition('Kf >= 0', gains.Kf, gains.Kf >= 0.0, '(18)'),
    ]


def violated_conditions(plant: PlantParams, gains: ControllerGains) -> List[str]:
    """Human-readable descriptions of the violated stability conditions (empty if stable)."""
    return [f'{c.expression} {c.equation} is violated: it is {c.value!r}'
            for c in stability_conditions(plant, gains) if not c.holds]
