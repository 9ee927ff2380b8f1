"""
The control law (3) at a tick's state, compiled: what the kernel's sampled loop holds.

The kernel's copies of ``model.control.control_force`` and of ``model.dynamics.
contact_force_at``, the only compiled ones. They must stay the same floating-point operations
in the same order as those (numba without fastmath neither reorders nor fuses them), so that
``simulate(control='sampled')``, run in the kernel, and a lockstep ROS loop, whose controller
evaluates ``control_force`` in Python, agree to the bit; ``test/test_kernel.py`` holds them
equal on random inputs.
"""

from impact_sim_ros.model.integrate.contact_stepper import hertz_force
from impact_sim_ros.model.integrate.jit import njit


@njit
def contact_force_at(x, contact, H, p):
    """
    Return the contact force at one state ``x`` = (x1, x1', x2, x2') [N], 0 outside contact.

    ``model.dynamics.contact_force_at`` (what ``Plant.fw`` gives) in the kernel: ``contact``
    is the integrator's contact state, the force is cut at 0 as Python's ``max(0.0, force)``
    cuts it (0 for a NaN too).
    """
    u = x[0] - x[2]
    if not contact or u <= 0.0:
        return 0.0
    force = hertz_force(u, x[1] - x[3], H, p)
    return force if force > 0.0 else 0.0


@njit
def control_law(x1, v1, fw, gains):
    """
    Return f = -Kp (x1 - xd) - Kv x1' - Kf fw x1' [N] (3), ``gains`` = (Kp, Kv, Kf, xd).

    ``model.control.control_force`` in the kernel: keep the two the same operations.
    """
    Kp, Kv, Kf, xd = gains
    return -Kp * (x1 - xd) - Kv * v1 - Kf * fw * v1
