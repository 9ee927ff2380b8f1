"""
The columns fw, f and V of a simulated trajectory, compiled: one pass over its samples.

``simulate`` evaluates the contact force (4), the control law (3) and the Lyapunov function
(8)-(11) at every output sample. As NumPy array expressions that was some thirty passes over
the arrays (measured: 75 us of a 0.6 ms events-only run of case 1, 60 us of a sweep's 2 ms
point); here it is one loop. The laws are the compiled copies of
``model.dynamics.contact_force`` (per sample, as ``tick_law.contact_force_at``: the
integrator's flag, the force cut at 0), of ``model.control.control_force``
(``tick_law.control_law``) and of ``model.lyapunov.lyapunov`` without the springs' pre-load
at the equilibrium (fw* = 0: the paper's V, ``xd <= 0`` among others; with a pre-load
``simulate`` keeps the NumPy V). They must stay the same floating-point operations in the same
order as those (numba without fastmath neither reorders nor fuses them; ``u ** 2.5`` is the
same libm ``pow`` as NumPy's, with or without numba), so that the columns are the bits the
array expressions give; ``test/test_sample_law.py`` holds them equal on random inputs, on
every case of Table 1 and without numba.

``dissipation_columns`` does the same for the sweep's dissipated energies
(``sweeps.metrics.dissipated_energies``): the terms of ``model.lyapunov.dissipation`` at every
sample, summed in the two pairs that metric integrates.
"""

from impact_sim_ros.model.integrate.jit import njit
from impact_sim_ros.model.integrate.tick_law import contact_force_at, control_law


@njit
def lyapunov_at(x1, v1, x2, v2, contact, constants):
    """
    Return V at one state without pre-load (``model.lyapunov.lyapunov`` for fw* = 0).

    ``V = (k1+Kp)(x1-x1*)^2 + m1 v1^2 + k2 (x2-x2*)^2 + m2 v2^2 + (4/5) H max(u, 0)^(5/2)
    [contact]``, ``constants`` = (k1 + Kp, x1*, m1, k2, x2*, m2, (4/5) H); the power is taken
    only where u > 0 (or NaN), as ``lyapunov.positive_power`` takes it.
    """
    stiffness, x1_rest, m1, k2, x2_rest, m2, hertz = constants
    u = x1 - x2
    # Squares as products, as NumPy's ``** 2`` takes them: Python's ``** 2`` (the path without
    # numba) is libm's pow, which is not correctly rounded and differs by an ulp here and there.
    d1, d2 = x1 - x1_rest, x2 - x2_rest
    quadratic = (stiffness * (d1 * d1) + m1 * (v1 * v1) + k2 * (d2 * d2) + m2 * (v2 * v2))
    power = 0.0 if u <= 0.0 else u ** 2.5
    return quadratic + (hertz * power if contact else 0.0)


@njit
def sample_columns(x1, v1, x2, v2, contact, H, p, gains, lyapunov_constants, fw, f, V):
    """
    Fill ``fw``, ``f`` and ``V`` at every sample of the states ``x1, v1, x2, v2``.

    ``fw``: the force (4) where the flag ``contact`` says contact (``H``, ``p``), else 0;
    ``f``: the law (3) of ``gains`` = (Kp, Kv, Kf, xd) at the sample and its ``fw``; ``V``:
    ``lyapunov_at`` with ``lyapunov_constants``. An empty ``f`` or ``V`` is not filled (sampled
    control holds its forces; V with a pre-load is NumPy's).
    """
    want_f, want_V = len(f) > 0, len(V) > 0
    for i in range(len(x1)):
        force = contact_force_at((x1[i], v1[i], x2[i], v2[i]), contact[i], H, p)
        fw[i] = force
        if want_f:
            f[i] = control_law(x1[i], v1[i], force, gains)
        if want_V:
            V[i] = lyapunov_at(x1[i], v1[i], x2[i], v2[i], contact[i], lyapunov_constants)


@njit
def dissipation_at(v1, v2, u, du, fw, contact, constants):
    """
    Return the dampers' and the contact's terms of -V' (14)/(20) at one sample.

    ``model.lyapunov.dissipation`` summed in pairs: ``damping_manipulator + damping_wall`` =
    ``2 (c1 + Kv) x1'^2 + 2 c2 x2'^2`` and ``contact_loss + impact_control`` =
    ``2 p H max(u, 0)^(3/2) u'^2 + 2 Kf fw x1'^2``, the latter 0 outside contact;
    ``constants`` = (2 (c1 + Kv), 2 c2, 2 p H, 2 Kf), each product as NumPy forms it.
    """
    manipulator, wall, loss, control = constants
    damping = manipulator * (v1 * v1) + wall * (v2 * v2)
    if not contact:
        return damping, 0.0
    power = 0.0 if u <= 0.0 else u ** 1.5
    return damping, loss * power * (du * du) + control * fw * (v1 * v1)


@njit
def dissipation_columns(x1, v1, x2, v2, fw, contact, p, constants, u, w, damping, in_contact):
    """
    Fill the penetration ``u``, the force factor ``w`` = 1 + p u' and ``dissipation_at``.

    At every sample: ``damping`` and ``in_contact`` receive the two terms, ``u`` and ``w`` the
    switching functions of the contact condition (7) that ``sampled_check.contact_fraction``
    interpolates.
    """
    for i in range(len(x1)):
        u[i] = x1[i] - x2[i]
        du = v1[i] - v2[i]
        w[i] = 1.0 + p * du
        damping[i], in_contact[i] = dissipation_at(v1[i], v2[i], u[i], du, fw[i], contact[i],
                                                   constants)
