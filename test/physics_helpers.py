"""
Checks of the core's physics shared by the test modules.

V decreases along every trajectory of the model but one kind of instant: when contact ends by
the velocity condition (u > 0) and returns before u reaches 0, V jumps up by the Hertz term of
V at the return (MODEL.md, Appendix 2). Hypothesis finds such returns with random parameters.
"""

from impact_sim_ros.model.lyapunov import HERTZ_WEIGHT


def assert_decreases_but_for_returns(result, check):
    """
    Check that V decreases but where the contact returns inside the wall.

    There V jumps up by the Hertz term a H u^(5/2) (the model's own discontinuity, MODEL.md):
    every increase must be the first sample after such a return, and at most that jump.
    """
    returns = [event for event in result.events
               if event.entering and event.state[0] - event.state[2] > 0.0]
    for time, increase in check.violations:
        assert time in check.jumps_up, (f'V rises by {increase:g} at t = {time} s, not at a '
                                        f'return into contact', check.violations[:3])
        event = max((event for event in returns if event.t <= time), key=lambda e: e.t)
        jump = HERTZ_WEIGHT * result.scenario.plant.H * (event.state[0] - event.state[2]) ** 2.5
        assert increase <= jump, (time, increase, jump)
