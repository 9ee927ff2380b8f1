"""
The analysis' one input, ``Trajectory``: from a recorded log and from a sampled simulation.

A sampled-control simulation is analysed as the lockstep log the ROS loop would record. The
reference here is that log built by hand, as the sweep metrics built it before
``Trajectory.from_simulation``: one state per output sample, the command answering it stamped
with it, ``plant.mode`` lockstep and the sample rate; the analyses must agree exactly.
"""

from impact_sim_ros.analysis import analyze, Trajectory
from impact_sim_ros.bag.reader import (
    CommandSamples, read_log, RecordedLog, RecordedParameters, StateSamples)
from impact_sim_ros.errors import AnalysisError
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
from mcap_fixtures import case_run, delayed_run, write_log
import numpy as np
import pytest


def lockstep_log(result) -> RecordedLog:
    """Return the lockstep log of a sampled ``result`` output at its ticks, built by hand."""
    stamp = np.round(result.t * 1e9).astype(np.int64)
    t = stamp / 1e9
    states = StateSamples(stamp_ns=stamp, t=t, log_time_ns=stamp, x1=result.x1, v1=result.v1,
                          x2=result.x2, v2=result.v2, fw=result.fw)
    commands = CommandSamples(stamp_ns=stamp, t=t, f=result.f, log_time_ns=stamp)
    parameters = RecordedParameters(
        initial={'plant.mode': 'lockstep', 'plant.rate_hz': float(result.sample_rate)},
        changes=[])
    return RecordedLog(path='<simulation>', profile='', library='', states=states,
                       commands=commands, parameters=parameters, counts={}, truncated=False,
                       warnings=[])


@pytest.mark.parametrize('case, rate', [(1, 50.0), (2, 1000.0), (3, 200.0), (5, 1000.0)])
def test_a_simulation_is_analysed_as_its_lockstep_log(case, rate):
    result = simulate(preset(case), 2.0, control='sampled', sample_rate=rate, output_rate=rate)
    reference = analyze(lockstep_log(result), result.scenario)
    for source in (result, Trajectory.from_simulation(result)):
        analysis = analyze(source)
        assert analysis.to_json() == reference.to_json()
        assert analysis.summary() == reference.summary()
        np.testing.assert_array_equal(analysis.excess, reference.excess)
    assert analysis.verdict in ('decrease', 'degraded')
    assert analysis.params['source'] == 'scenario' and analysis.params['mode'] == 'lockstep'


def test_a_simulation_and_its_recorded_log_agree(tmp_path):
    run = case_run(3, 2.0)
    write_log(tmp_path / 'case3.mcap', run)
    log = read_log(str(tmp_path / 'case3.mcap'))
    from_log, from_result = Trajectory.from_log(log), Trajectory.from_simulation(run.result)
    for name in ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'stamp_ns'):
        np.testing.assert_array_equal(getattr(from_log, name), getattr(from_result, name))
    np.testing.assert_array_equal(from_log.commands.f, from_result.commands.f)
    assert (from_log.mode, from_log.rate_hz) == (from_result.mode, from_result.rate_hz)
    assert from_log.segments == from_result.segments
    assert from_log.source == 'log metadata' and from_log.path == str(tmp_path / 'case3.mcap')
    recorded, simulated = analyze(log).to_json(), analyze(run.result).to_json()
    for key in ('verdict', 'V0', 'V_end', 'tolerance', 'max_excess', 'energy_balance',
                'impacts', 'convergence', 'loop'):
        assert recorded[key] == simulated[key], key


@pytest.mark.parametrize('delay', [1, 6])
def test_a_delayed_simulation_is_the_log_of_a_plant_holding_each_command_late(tmp_path, delay):
    """The log: the core Plant under the plant node's rule (MODEL.md's start: f = 0, code none)."""
    run = delayed_run(preset(3), 1.0, 200.0, delay, max_command_delay=1.0, wait_for_first=False)
    write_log(tmp_path / 'delayed.mcap', run)
    from_log = Trajectory.from_log(read_log(str(tmp_path / 'delayed.mcap')))
    result = simulate(preset(3), 1.0, control='sampled', sample_rate=200.0, output_rate=200.0,
                      delay=delay)
    from_result = Trajectory.from_simulation(result)
    for name in ('t', 'x1', 'v1', 'x2', 'v2', 'fw', 'stamp_ns'):
        np.testing.assert_allclose(getattr(from_log, name), getattr(from_result, name),
                                   rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(from_log.commands.f, from_result.commands.f, rtol=0.0, atol=1e-12)
    for name in ('stamp_ns', 'f', 'delay_s', 'code'):
        np.testing.assert_allclose(getattr(from_log.applied, name),
                                   getattr(from_result.applied, name), rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(from_result.applied.code[:delay], 1)  # none: f = 0
    loop = analyze(from_result).loop
    assert loop['command_delay_max_ticks'] == pytest.approx(delay, rel=1e-12)
    assert loop['none_ticks'] == delay and loop['source'] == '/plant/applied'


def test_another_scenario_replaces_the_simulations():
    result = simulate(preset(3), 0.5, control='sampled', sample_rate=1000.0,
                      output_rate=1000.0)
    trajectory = Trajectory.from_simulation(result, preset(4))
    assert trajectory.segments[0].gains == preset(4).gains
    assert analyze(result, preset(4)).to_json() == analyze(trajectory).to_json()


def test_what_cannot_be_analysed():
    continuous = simulate(preset(3), 0.1)
    with pytest.raises(AnalysisError, match='continuous-control'):
        analyze(continuous)
    sampled = simulate(preset(3), 0.1, control='sampled', output_rate=1000.0)
    with pytest.raises(TypeError, match='has its parameters'):
        analyze(Trajectory.from_simulation(sampled), preset(3))
    with pytest.raises(TypeError, match='cannot analyse a dict'):
        analyze({})
