"""The plant loop's period histogram and counters (ros/loop_statistics.py), without rclpy.init."""

from impact_sim_ros.ros.loop_statistics import LoopStatistics, RunPeriods
import numpy as np
import pytest


@pytest.mark.parametrize('q', [0.5, 0.9, 0.99])
def test_run_quantiles_are_within_half_a_percent(q):
    periods = np.random.default_rng(5).lognormal(np.log(1e-3), 0.3, 20000)
    run = RunPeriods()
    for period in periods:
        run.add(float(period))
    exact = np.sort(periods)[int(q * len(periods))]
    assert run.quantile(q) == pytest.approx(exact, rel=0.005)
    assert run.max == periods.max()


def test_an_empty_run_reports_zero():
    assert RunPeriods().quantile(0.99) == 0.0


def test_periods_count_for_the_run_from_the_first_tick():
    stats = LoopStatistics()
    stats.periods.append(0.5)
    assert stats.periods.run.count == 0 and stats.run_wall_time == 0.0
    stats.ticks = 1
    stats.periods.append(0.001)
    stats.ticks = 2
    assert stats.periods.run.count == 1 and len(stats.periods) == 2
    assert stats.ticks == 2 and stats.run_wall_time >= 0.0
