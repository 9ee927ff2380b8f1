"""The paper's control law (3) and the checks a controller applies to its gains."""

from typing import List, Optional

from impact_sim_ros.model.params import ControllerGains, PlantParams, violated_conditions


def control_force(x1: float, v1: float, fw: float, gains: ControllerGains) -> float:
    """
    Return f = -Kp (x1 - xd) - Kv x1' - Kf fw x1' [N] (3).

    The controller node's law. The offline sampled loop evaluates its compiled copy,
    ``integrate.tick_law.control_law``, in the kernel: the two must stay the same operations in
    the same order, so that a lockstep run reproduces ``simulate(control='sampled')`` bit for
    bit (``test/test_kernel.py`` holds them equal).
    """
    return -gains.Kp * (x1 - gains.xd) - gains.Kv * v1 - gains.Kf * fw * v1


def gain_problems(gains: ControllerGains, k1: Optional[float],
                  c1: Optional[float]) -> List[str]:
    """
    Describe the stability conditions that ``gains`` break with the plant's ``k1``, ``c1``.

    Where the plant's values are unknown (None) they count as 0, which is conservative:
    k1, c1 >= 0 for every valid plant.
    """
    plant = PlantParams(m1=1.0, k1=0.0 if k1 is None else k1, c1=0.0 if c1 is None else c1,
                        m2=1.0, k2=0.0, c2=0.0, H=1.0, p=0.0)
    return violated_conditions(plant, gains)
