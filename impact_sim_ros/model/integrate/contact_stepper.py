"""
DOP853 steps of the contact dynamics, unrolled into straight-line float code.

The state has four components, so NumPy's per-call overhead would dominate a step; a step
written out as scalar arithmetic on local variables costs a fraction of that. The code is
generated once at import from the Butcher tableau (``dop853_tables``) and the right-hand sides
below, so the tableau is written down once and cannot drift from the code that uses it.

Both control modes share one right-hand side with different constants:

    m1 x1'' = F0 - K1 x1 - C1 x1' - fw (1 + Kf x1')
    m2 x2'' = -k2 x2 - c2 x2' + fw

Sampled control holds f: F0 = f, K1 = k1, C1 = c1, Kf = 0. Continuous control closes the loop
(3): F0 = Kp xd, K1 = k1 + Kp, C1 = c1 + Kv, Kf = Kf.

The steppers integrate the contact phase only, with fw = H u^(3/2) (1 + p u') not cut off at
u' = -1/p: the velocity condition is an event that the integrator locates, and a right-hand
side that stays smooth across it keeps every trial step, including those that overshoot the
event, smooth in its length, so that the root finder converges (discontinuity locking).

Two steppers:

- ``step`` integrates in time t, with fw the contact law (4), (7).
- ``step_w`` integrates in w = sqrt(u), the square root of the penetration, carrying the time
  offset as a fifth component: dx/dw = (2 w / u') dx/dt. fw = H w^3 (1 + p u') is analytic in
  w, whereas H u^(3/2) has an unbounded second derivative in t where a contact starts or ends
  (MODEL.md). Near the boundary, where u' is far from zero, the solution is smooth in w and a
  few steps cross the layer that costs a time stepper many rejected steps.
"""

import math
import os
from typing import NamedTuple

from impact_sim_ros.model.integrate import tables
from impact_sim_ros.model.integrate.dop853 import dense, dense_w, step, step_w  # noqa: F401
from impact_sim_ros.model.integrate.jit import njit


class StepConstants(NamedTuple):
    """The constants of the right-hand side (see the module docstring)."""

    F0: float
    K1: float
    C1: float
    Kf: float
    inv_m1: float
    k2: float
    c2: float
    inv_m2: float
    H: float
    p: float


_FORCES = """\
    A1 = (F0 - K1 * X1 - C1 * V1 - fw * (1.0 + Kf * V1)) * inv_m1
    A2 = (fw - k2 * X2 - c2 * V2) * inv_m2
"""

_TIME_RHS = """\
    u = X1 - X2
    fw = H * u * sqrt(u) * (1.0 + p * (V1 - V2)) if u > 0.0 else 0.0
""" + _FORCES

_SQRT_RHS = """\
    du = V1 - V2
    J = 2.0 * W / du
    fw = H * W * W * W * (1.0 + p * du)
""" + _FORCES


class _Stepper(NamedTuple):
    components: tuple  # state variable names, and the stage variable each is seen as
    stage_names: tuple
    derivatives: tuple  # expressions of the stage derivative of each component
    rhs: str
    independent: str  # '' for autonomous right-hand sides, else the stage variable's name


_TIME = _Stepper(('x1', 'v1', 'x2', 'v2'), ('X1', 'V1', 'X2', 'V2'),
                 ('V1', 'A1', 'V2', 'A2'), _TIME_RHS, '')
_SQRT = _Stepper(('x1', 'v1', 'x2', 'v2', 'tau'), ('X1', 'V1', 'X2', 'V2', 'T'),
                 ('V1 * J', 'A1 * J', 'V2 * J', 'A2 * J', 'J'), _SQRT_RHS, 'W')


_STEP_DOCS = {
    'step': '''    """
    Advance the state (x1, x1', x2, x2') by one DOP853 step of ``h`` seconds.

    Arguments: the state, its derivative (the first stage), ``h``, the ``StepConstants``,
    ``rtol`` and ``atol``. Returns ``(state, derivative, error, stages)``: the 8th-order state
    at the step's end, the right-hand side there (the next step's first stage), the error norm
    (accept when <= 1) and the stages, which ``dense`` turns into the step's interpolant.
    """''',
    'step_w': '''    """
    Advance (x1, x1', x2, x2', t - t_start) by one DOP853 step of ``h`` in w = sqrt(u).

    Arguments: the five components, their w-derivative, ``w``, ``h``, the ``StepConstants``,
    ``rtol`` and ``atol``; returns as ``step`` does.
    """''',
}
_DENSE_DOC = '''    """
    Coefficients of the 7th-order interpolant of an accepted step, one tuple per component.

    ``interpolate`` evaluates them at a fraction of the step.
    """'''


def _k(comp: str, s: int) -> str:
    return f'k_{comp}_{s}'


def _combination(name: str, comp: str, weights) -> str:
    terms = ' + '.join(f'{w!r} * {_k(comp, j)}' for j, w in weights)
    return f'    {name} = ({terms})'


def _stage(spec: _Stepper, s: int) -> str:
    """Code that evaluates stage ``s`` from the earlier ones."""
    lines = []
    row = tables.A[s]
    for comp, stage_name in zip(spec.components, spec.stage_names):
        terms = ' + '.join(f'{a!r} * {_k(comp, j)}' for j, a in row)
        lines.append(f'    {stage_name} = {comp} + h * ({terms})' if terms
                     else f'    {stage_name} = {comp}')
    if spec.independent:
        lines.append(f'    {spec.independent} = w + {tables.C[s]!r} * h')
    lines.append(spec.rhs)
    lines.extend(f'    {_k(comp, s)} = {expression}'
                 for comp, expression in zip(spec.components, spec.derivatives))
    return '\n'.join(lines)


def _signature(spec: _Stepper, name: str) -> str:
    first = ', '.join(_k(comp, 0) for comp in spec.components)
    independent = 'w, ' if spec.independent else ''
    return f'def {name}({", ".join(spec.components)}, {first}, {independent}h, c, rtol, atol):'


def _generate_step(spec: _Stepper, name: str) -> str:
    # Stage 0 is the derivative at the start (first same as last), passed in by the caller.
    lines = [_signature(spec, name), _STEP_DOCS[name],
             '    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c']
    for s in range(1, tables.N_STAGES):
        lines.append(_stage(spec, s))
    for comp in spec.components:
        lines.append(_combination(f'd_{comp}', comp, tables.B))
        lines.append(f'    n_{comp} = {comp} + h * d_{comp}')
    # Stage 12 is the derivative at the new point: the error estimate and the next step use it.
    for comp, stage_name in zip(spec.components, spec.stage_names):
        lines.append(f'    {stage_name} = n_{comp}')
    if spec.independent:
        lines.append(f'    {spec.independent} = w + h')
    lines.append(spec.rhs)
    last = tables.N_STAGES
    lines.extend(f'    {_k(comp, last)} = {expression}'
                 for comp, expression in zip(spec.components, spec.derivatives))
    # Hairer's error norm: the 5th- and 3rd-order estimates combined, RMS over components.
    err5, err3 = [], []
    for comp in spec.components:
        lines.append(f'    w_{comp} = 1.0 / (atol + rtol * max(abs({comp}), abs(n_{comp})))')
        lines.append(_combination(f'e5_{comp}', comp, tables.E5) + f' * w_{comp}')
        lines.append(_combination(f'e3_{comp}', comp, tables.E3) + f' * w_{comp}')
        err5.append(f'e5_{comp} * e5_{comp}')
        err3.append(f'e3_{comp} * e3_{comp}')
    lines.append(f'    s5 = {" + ".join(err5)}')
    lines.append(f'    s3 = {" + ".join(err3)}')
    lines.append('    error = 0.0 if s5 == 0.0 else '
                 f'abs(h) * s5 / sqrt((s5 + 0.01 * s3) * {float(len(spec.components))!r})')
    new = ', '.join(f'n_{comp}' for comp in spec.components)
    derivative = ', '.join(_k(comp, last) for comp in spec.components)
    stages = ', '.join('(' + ', '.join(_k(comp, s) for comp in spec.components) + ')'
                       for s in range(tables.N_STAGES + 1))
    lines.append(f'    return ({new}), ({derivative}), error, ({stages})')
    return '\n'.join(lines) + '\n'


def _generate_dense(spec: _Stepper, name: str) -> str:
    """Code for the 7th-order interpolant of a step: three extra stages and its coefficients."""
    independent = 'w, ' if spec.independent else ''
    lines = [f'def {name}({", ".join(spec.components)}, n, stages, {independent}h, c):',
             _DENSE_DOC, '    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c']
    for s in range(tables.N_STAGES + 1):
        names = ', '.join(_k(comp, s) for comp in spec.components)
        lines.append(f'    {names} = stages[{s}]')
    for s in range(tables.N_STAGES + 1, tables.N_STAGES_EXTENDED):
        lines.append(_stage(spec, s))
    rows = []
    for index, comp in enumerate(spec.components):
        lines.append(f'    dy = n[{index}] - {comp}')
        f_old, f_new = _k(comp, 0), _k(comp, tables.N_STAGES)
        terms = ['dy', f'h * {f_old} - dy', f'2.0 * dy - h * ({f_new} + {f_old})']
        for r, row in enumerate(tables.D):
            lines.append(_combination(f'q{r}', comp, row))
            terms.append(f'h * q{r}')
        lines.append(f'    r_{comp} = ({", ".join(terms)})')
        rows.append(f'r_{comp}')
    lines.append(f'    return ({", ".join(rows)})')
    return '\n'.join(lines) + '\n'


GENERATED_MODULE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'dop853.py')
_HEADER = '''"""
DOP853 steps and interpolants of the contact dynamics (see ``contact_stepper``).

Generated by ``python -m impact_sim_ros.model.integrate.contact_stepper`` from the tableau
(``tables``) and the right-hand sides of ``contact_stepper``; do not edit. A file rather than
code built at import: numba caches compiled functions by their source file.
"""
# flake8: noqa - generated: long lines of tableau constants

from math import sqrt

from impact_sim_ros.model.integrate.jit import njit
'''


def generated_source() -> str:
    """Return the text of the ``dop853`` module (the four functions, compiled)."""
    sources = (_generate_step(_TIME, 'step'), _generate_dense(_TIME, 'dense'),
               _generate_step(_SQRT, 'step_w'), _generate_dense(_SQRT, 'dense_w'))
    return _HEADER + ''.join(f'\n\n@njit\n{source}' for source in sources)


def write_generated_module() -> None:
    """Write ``generated_source()`` to ``GENERATED_MODULE``."""
    with open(GENERATED_MODULE, 'w', encoding='utf-8') as stream:
        stream.write(generated_source())


@njit
def hertz_force(u, du, H, p):
    """
    Return the force law (4), ``H u^(3/2) (1 + p u')`` [N], for a penetration ``u > 0``.

    The kernel's one copy of ``dynamics.hertz_force``, the same operations in the same order
    (``u sqrt(u)``), so that the plant, the kernel's tick and the analysis agree to the bit.
    (The generated steppers write it inline, from ``_TIME_RHS``.)
    """
    return H * u * math.sqrt(u) * (1.0 + p * du)


@njit
def derivative(x1, v1, x2, v2, c: StepConstants):
    """Return the time derivative at one state: ``(x1', x1'', x2', x2'')``."""
    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c
    u = x1 - x2
    fw = hertz_force(u, v1 - v2, H, p) if u > 0.0 else 0.0
    return (v1, (F0 - K1 * x1 - C1 * v1 - fw * (1.0 + Kf * v1)) * inv_m1,
            v2, (fw - k2 * x2 - c2 * v2) * inv_m2)


@njit
def derivative_w(x1, v1, x2, v2, w, c: StepConstants):
    """Return the w-derivative of (x1, x1', x2, x2', t) at a state, w = sqrt(u); needs u' != 0."""
    F0, K1, C1, Kf, inv_m1, k2, c2, inv_m2, H, p = c
    du = v1 - v2
    jacobian = 2.0 * w / du
    fw = H * w * w * w * (1.0 + p * du)
    a1 = (F0 - K1 * x1 - C1 * v1 - fw * (1.0 + Kf * v1)) * inv_m1
    a2 = (fw - k2 * x2 - c2 * v2) * inv_m2
    return (v1 * jacobian, a1 * jacobian, v2 * jacobian, a2 * jacobian, jacobian)


if __name__ == '__main__':
    write_generated_module()
