"""analysis.impacts.simulation_impacts: a simulation's impacts against its exact events."""

from impact_sim_ros.analysis.impacts import simulation_impacts
from impact_sim_ros.model.restitution import restitution_coefficient
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
import numpy as np
import pytest


@pytest.mark.parametrize('case', [2, 5])
def test_impacts_of_a_continuous_simulation_match_its_events(case):
    result = simulate(preset(case), duration=3.0, output_rate=1000.0)
    impacts = simulation_impacts(result)
    intervals = result.contact_intervals
    assert len(impacts) == len(intervals)
    np.testing.assert_allclose([impact.t_start for impact in impacts],
                               [interval.start for interval in intervals], atol=1e-6)
    events = result.events
    pairs = [(a, b) for a, b in zip(events[:-1], events[1:]) if a.entering and not b.entering]
    exact = [-(b.state[1] - b.state[3]) / (a.state[1] - a.state[3]) for a, b in pairs]
    measured = [impact.e_measured for impact in impacts if impact.e_measured is not None]
    np.testing.assert_allclose(measured, exact, atol=1e-4)
    first = impacts[0]
    assert first.e_predicted == restitution_coefficient(result.scenario.plant.p,
                                                        first.v_approach)
