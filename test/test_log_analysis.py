"""
The Lyapunov analysis of logs, against the core's own sampled-control simulation.

Tolerances used here, and why:

- Contact times: the analysis interpolates u between the 1 kHz samples with a cubic Hermite
  polynomial (u and u' are both recorded); against the exact event times of the simulation it
  is within ~1e-9 s, asserted to 1e-6 s (1e-3 of a tick).
- Restitution from the log against e from the exact contact events: within ~3e-6 (the
  velocities at the interpolated crossings), asserted to 1e-5.
- Restitution against (A15)/(A16): (A16) is the law of two free bodies. In the closed loop the
  springs, the dampers and the controller act during contacts of 0.09-0.3 s. In case 2 (no
  damping) the measured e is within 0.015 of (A16), asserted to 0.02. In cases 3 and 5 the
  damping Kv = 3, c1, c2 takes energy during the contact too, so e lies 0.15-0.4 below (A16);
  asserted only that it is below, and positive.
"""

import dataclasses
import json

from impact_sim_ros.analysis import analyze
from impact_sim_ros.analysis.decrease import check_decrease
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.errors import AnalysisError
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.integrate.integrator import DEFAULT_ATOL, DEFAULT_RTOL
from impact_sim_ros.model.params import ControllerGains
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset, Scenario
from mcap_fixtures import case_run, lockstep_run, log_bytes, realtime_run, Run, write_log
import numpy as np
import pytest

DURATION = 20.0
REQUIRED_KEYS = {'verdict', 'V0', 'V_end', 'samples', 'tolerance', 'violations', 'max_increase',
                 'energy_balance', 'impacts', 'segments', 'params', 'convergence'}
IMPACT_KEYS = {'t_start', 't_end', 'v_approach', 'v_rebound', 'e_measured', 'e_predicted',
               'peak_force', 'peak_penetration', 'dV'}


def analyse_run(run, path, scenario=None, **options):
    write_log(path, run, **options)
    return analyze(read_log(str(path)), scenario)


@pytest.fixture(scope='module')
def analyses(tmp_path_factory):
    folder = tmp_path_factory.mktemp('analysis')
    return {case: analyse_run(case_run(case, DURATION), folder / f'case{case}.mcap')
            for case in (2, 3, 5)}


def event_pairs(result):
    """(t_enter, t_leave, e) of every completed contact, from the exact events."""
    events = result.events
    pairs = []
    for enter, leave in zip(events, events[1:]):
        if enter.entering and not leave.entering:
            approach = enter.state[1] - enter.state[3]
            rebound = -(leave.state[1] - leave.state[3])
            pairs.append((enter.t, leave.t, rebound / approach))
    return pairs


@pytest.mark.parametrize('case', [2, 3, 5])
def test_cases_against_the_simulation(analyses, case):
    analysis = analyses[case]
    result = case_run(case, DURATION).result
    assert analysis.verdict == 'decrease', analysis.summary()
    assert analysis.violation_count == 0
    assert analysis.samples == result.t.size
    # Same data, same V: the ratio matches to rounding.
    assert analysis.V_end / analysis.V0 == pytest.approx(result.V[-1] / result.V[0], rel=1e-12)
    intervals = result.contact_intervals
    assert len(analysis.impacts) == len(intervals)
    for impact, interval in zip(analysis.impacts, intervals):
        assert impact.t_start == pytest.approx(interval.start, abs=1e-6)
        if not interval.ongoing:
            assert impact.t_end == pytest.approx(interval.end, abs=1e-6)
        assert impact.ongoing == interval.ongoing
    completed = [impact for impact in analysis.impacts if impact.e_measured is not None]
    pairs = event_pairs(result)
    assert len(completed) == len(pairs) > 0
    for impact, (_, _, exact) in zip(completed, pairs):
        assert impact.e_measured == pytest.approx(exact, abs=1e-5)
        assert 0.0 < impact.e_measured < 1.0
        if case == 2:
            assert impact.e_measured == pytest.approx(impact.e_predicted, abs=0.02)
        else:
            assert impact.e_measured < impact.e_predicted
        assert impact.dV < 0.0
        assert impact.peak_force > 0.0 and impact.peak_penetration > 0.0
    assert analysis.energy_balance['max_residual_rel'] < 1e-3
    assert analysis.energy_balance['jumps_up'] == []


def test_convergence_figures(analyses):
    # MODEL.md: case 2 ends near 0.1 V(0); case 3 below 1e-4 V(0); case 5 presses on at rest.
    assert analyses[2].convergence['V_ratio'] == pytest.approx(0.11, abs=0.02)
    assert analyses[2].convergence['settled_at'] is None
    assert analyses[3].convergence['V_ratio'] < 1e-4
    assert 5.0 < analyses[3].convergence['settled_at'] < DURATION
    assert analyses[3].convergence['permanent_contact_since'] is None
    case5 = analyses[5].convergence
    assert 0.5 < case5['permanent_contact_since'] < 2.0
    force = case5['final_force']
    assert force['fw_end'] == pytest.approx(force['fw_equilibrium'], rel=0.01)


def test_sampled_increases_are_explained_not_violations(analyses):
    # Case 2 has no damping: the held spring force pumps energy in between impacts, so V rises
    # at many samples. A check of V alone calls that a violation; the held-force bound does not.
    analysis = analyses[2]
    assert analysis.max_increase['dV'] > 1e-7
    assert analysis.max_increase['excess'] < 0.0
    naive = check_decrease(analysis.t, analysis.V)
    assert naive.verdict == 'violated'
    assert analysis.energy_balance['sampling_work'] > 0.0
    assert analysis.tolerance < 1e-8 * analysis.V0


def test_json_and_summary(analyses):
    analysis = analyses[3]
    data = analysis.to_json()
    assert REQUIRED_KEYS <= set(data)
    text = json.dumps(data, allow_nan=False)
    assert json.loads(text)['verdict'] == 'decrease'
    assert all(IMPACT_KEYS <= set(impact) for impact in data['impacts'])
    assert {'t', 'dV'} <= set(data['max_increase'])
    assert 'max_residual_rel' in data['energy_balance']
    assert data['params']['plant']['k2'] == 300.0 and data['params']['source'] == 'log metadata'
    summary = analysis.summary()
    assert 'V decreases' in summary and 'impact(s)' in summary


@pytest.mark.parametrize('case', [2, 3])
def test_planted_increase_is_a_violation_at_its_time(analyses, tmp_path, case):
    run = case_run(case, DURATION)
    planted = run.copy()
    # The wall rests (x2' = 0) until the first impact; kick its recorded velocity at t = 0.2 s
    # so that V rises by m2 * 0.05^2 = 0.025 J, more than the tick dissipates.
    index = 200
    assert planted.v2[index] == 0.0
    planted.v2[index] = 0.05
    analysis = analyse_run(planted, tmp_path / 'planted.mcap')
    assert analysis.verdict == 'violated'
    assert [violation['t'] for violation in analysis.violations] == [0.2]
    assert analysis.violations[0]['dV'] > 0.0
    assert analysis.max_excess['t'] == 0.2
    # The excess is the planted energy exactly: x2' enters neither the mismatch nor the force.
    added = analysis.excess[index] - analyses[case].excess[index]
    assert added == pytest.approx(10.0 * 0.05 ** 2, rel=1e-12)
    # The next tick takes it back: a decrease, no violation.
    assert analysis.dV[index + 1] < 0.0


def test_the_tolerance_is_the_boundary(tmp_path):
    run = case_run(3, DURATION)
    reference = analyse_run(run, tmp_path / 'reference.mcap')
    index = 150
    tolerance = reference.tolerances[index]
    margin = -reference.excess[index]
    for factor, verdict in ((100.0, 'violated'), (0.01, 'decrease')):
        planted = run.copy()
        # V gains m2 x2'^2 = 10 x2'^2 at a sample where the wall rests.
        planted.v2[index] = np.sqrt((margin + factor * tolerance) / 10.0)
        analysis = analyse_run(planted, tmp_path / f'planted{factor:g}.mcap')
        assert analysis.verdict == verdict, (factor, analysis.max_excess)


def test_unstable_gains_are_violations(tmp_path):
    base = preset(3)
    gains = ControllerGains(Kp=15.0, Kv=-1.0, Kf=0.0, xd=0.0)  # c1 + Kv < 0 breaks (15)
    scenario = Scenario(plant=base.plant, gains=gains, initial=base.initial, name='unstable')
    analysis = analyse_run(lockstep_run(scenario, 2.0), tmp_path / 'unstable.mcap')
    assert analysis.verdict == 'violated'
    assert analysis.violation_count > 100
    assert any('(15)' in reason for reason in analysis.reasons)


def test_integrator_tolerances_are_the_models_defaults(tmp_path):
    # The plant node declares no rtol/atol: it integrates with the integrator's defaults, and
    # the analysis takes those whatever a log's parameters hold, unless it is given others.
    path = tmp_path / 'case3.mcap'
    write_log(path, case_run(3, 1.0))
    log = read_log(str(path))
    plant = Plant(preset(3).plant, preset(3).initial, 1000.0)
    assert (plant.integrator.rtol, plant.integrator.atol) == (DEFAULT_RTOL, DEFAULT_ATOL)
    baseline = analyze(log)
    assert (baseline.params['integrator_rtol'], baseline.params['integrator_atol']) == (
        DEFAULT_RTOL, DEFAULT_ATOL)
    initial = {**log.parameters.initial, 'plant.rtol': 1e-3, 'plant.atol': 1e-3}
    foreign = dataclasses.replace(log, parameters=dataclasses.replace(log.parameters,
                                                                      initial=initial))
    assert analyze(foreign).to_json() == baseline.to_json()
    loose = analyze(log, rtol=1e-6, atol=1e-9)
    assert (loose.params['integrator_rtol'], loose.params['integrator_atol']) == (1e-6, 1e-9)
    assert loose.tolerance > 100.0 * baseline.tolerance


def test_segments_at_parameter_changes(tmp_path):
    scenario = preset(3)
    changes = [(2000, '/controller', 'Kv', 6.0), (3000, '/plant', 'k2', 400.0)]
    run = lockstep_run(scenario, 5.0, changes=changes)
    analysis = analyse_run(run, tmp_path / 'changes.mcap')
    assert analysis.verdict == 'decrease', analysis.summary()
    segments = analysis.segments
    bounds = [(s['t_start'], s['t_end']) for s in segments]
    assert bounds == [(0.0, 1.999), (2.0, 2.999), (3.0, 5.0)]
    assert [s['controller']['Kv'] for s in segments] == [3.0, 6.0, 6.0]
    assert [s['plant']['k2'] for s in segments] == [300.0, 300.0, 400.0]
    assert segments[1]['changes'] == ['controller.Kv = 6.0']
    assert all(s['verdict'] == 'decrease' for s in segments)
    # Without the change events the wall's new stiffness is energy from nowhere.
    blind = analyse_run(run, tmp_path / 'blind.mcap',
                        topics=['/plant/state', '/controller/command'])
    assert len(blind.segments) == 1
    assert blind.verdict == 'violated'


def test_truncated_log_gives_a_partial_analysis(tmp_path):
    run = case_run(3, DURATION)
    path = tmp_path / 'cut.mcap'
    data = log_bytes(run)
    path.write_bytes(data[:len(data) // 2])
    analysis = analyze(read_log(str(path)))
    assert analysis.verdict == 'decrease'
    assert analysis.log['truncated']
    assert 0.3 * len(run) < analysis.samples < 0.6 * len(run)
    assert any('truncated' in warning for warning in analysis.warnings)


def delayed_run(scenario, duration, rate=1000.0):
    """Return a realtime-like run: the command answering state k is held from tick k + 1."""
    plant = Plant(scenario.plant, scenario.initial, rate)
    ticks = int(round(duration * rate))
    out = np.empty((ticks + 1, 6))
    stamps = np.empty(ticks + 1, dtype=np.int64)
    held = 0.0
    for k in range(ticks + 1):
        x, fw = plant.state, plant.fw
        force = control_force(x[0], x[1], fw, scenario.gains)
        out[k] = (*x, fw, force)
        stamps[k] = plant.stamp_ns
        if k < ticks:
            plant.step(held)
        held = force
    return Run(scenario=scenario, rate=rate, stamp_ns=stamps, x1=out[:, 0], v1=out[:, 1],
               x2=out[:, 2], v2=out[:, 3], fw=out[:, 4], force=out[:, 5])


def test_realtime_logs_allow_any_recent_command(tmp_path):
    # Case 2 has no damping to hide a wrong held force: taken for a lockstep log (the command
    # of state k held in tick k) the one-tick latency is energy from nowhere; as a realtime
    # log, whose held forces are not recorded, it passes.
    run = delayed_run(preset(2), 3.0)
    assert analyse_run(run, tmp_path / 'lockstep.mcap', mode='lockstep').verdict == 'violated'
    analysis = analyse_run(run, tmp_path / 'realtime.mcap', mode='realtime')
    assert analysis.verdict == 'decrease'
    assert any('realtime log' in warning for warning in analysis.warnings)


COMMAND_TIMEOUT_TICKS = 50  # the fixture's plant.command_timeout, 0.05 s, at 1 kHz


@pytest.fixture(scope='module')
def stalled_run():
    # Case 2 has no damping: a held force taken wrongly shows at once. The plant's timer stalls
    # 0.12 s at t = 0.3 s; the late callback takes the command answering state 300, fresh by
    # its receipt, and integrates the 120 missed ticks with it. Then, as on a loaded machine,
    # the plant takes one command per callback: it holds commands 120 ticks old from then on.
    return realtime_run(preset(2), 2.0, stalls=[(300, 0.12)], commands_per_tick=1)


def test_realtime_catch_up_burst_after_a_stall_is_no_violation(tmp_path, stalled_run):
    held = stalled_run.held_command
    ticks = np.arange(held.size)
    old = (held >= 0) & (ticks - held > COMMAND_TIMEOUT_TICKS)
    # The scenario: many ticks hold a command stamped more than command_timeout before them
    # (which a check of the commands stamped in the last command_timeout misses).
    assert np.count_nonzero(old) > 1000
    assert np.all(held[300:420] == 300)
    analysis = analyse_run(stalled_run, tmp_path / 'stall.mcap', mode='realtime')
    assert analysis.violation_count == 0, analysis.summary()
    assert any('realtime log without /plant/applied' in warning
               for warning in analysis.warnings)
    # No violation, but a degraded loop: from the stall on it holds commands 120 ticks old,
    # and case 2 at a delay of 100 ticks puts in about all the collisions take out. The
    # share is the candidate check's estimate (the log does not record the held forces).
    assert analysis.verdict == 'degraded', analysis.summary()
    assert analysis.loop['degraded_by'][0] == 'hold_share'
    assert analysis.loop['hold_share_estimated']
    assert analysis.loop['hold_share'] > 0.5
    # As a lockstep log (the command answering state k held in tick k) it is no valid run.
    assert analyse_run(stalled_run, tmp_path / 'stall_lockstep.mcap',
                       mode='lockstep').verdict == 'violated'


def test_planted_increase_in_a_realtime_log_is_a_violation(tmp_path, stalled_run):
    planted = stalled_run.copy()
    index = 200  # before the first impact: the wall rests
    assert planted.v2[index] == 0.0
    planted.v2[index] = 0.05
    analysis = analyse_run(planted, tmp_path / 'planted_realtime.mcap', mode='realtime')
    assert analysis.verdict == 'violated'
    assert [violation['t'] for violation in analysis.violations] == [0.2]
    # No candidate force explains it: the excess is still most of the planted m2 x2'^2.
    assert analysis.violations[0]['excess'] > 0.9 * 10.0 * 0.05 ** 2


def test_realtime_commands_count_from_their_receipt(tmp_path):
    # The controller answers 20 ms late; the plant holds each command from its receipt on, so
    # the log (the recorder's receive times) explains every tick. Logged as received 30 ms
    # later than the plant used them, the commands held cannot explain the ticks any more.
    run = realtime_run(preset(2), 2.0, answer_latency=0.02)
    late = analyse_run(run, tmp_path / 'late.mcap', mode='realtime')
    # Explained, though degraded: a 20-tick delay in case 2 (no dampers) undoes half of what
    # the collisions dissipate (module docstring of analysis.loop_figures: 0.52).
    assert late.violation_count == 0
    assert late.verdict == 'degraded' and late.loop['degraded_by'] == ['hold_share']
    shifted = run.copy(command_receipt_ns=run.command_receipt_ns + 30_000_000)
    analysis = analyse_run(shifted, tmp_path / 'shifted.mcap', mode='realtime')
    assert analysis.verdict == 'violated'


def test_lost_messages_are_gaps_not_violations(tmp_path):
    run = case_run(3, DURATION)
    keep = np.r_[0:1000, 1100:len(run)]
    holed = run.copy(**{name: getattr(run, name)[keep] for name in (
        'stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')})
    analysis = analyse_run(holed, tmp_path / 'holed.mcap')
    assert analysis.verdict == 'decrease'
    assert analysis.energy_balance['gaps'] == 1
    assert any('gap' in warning for warning in analysis.warnings)


def test_parameters_from_a_scenario(tmp_path):
    run = case_run(3, DURATION)
    path = tmp_path / 'no_parameters.mcap'
    write_log(path, run, parameters=False)
    log = read_log(str(path))
    with pytest.raises(AnalysisError, match='--params-file'):
        analyze(log)
    analysis = analyze(log, preset(3))
    assert analysis.verdict == 'decrease' and analysis.params['source'] == 'scenario'
    # A scenario that is not the plant's shows up in the contact force.
    wrong = Scenario(plant=preset(3).plant.replace(H=2e4), gains=preset(3).gains,
                     initial=preset(3).initial)
    assert any('recorded fw differs' in warning for warning in analyze(log, wrong).warnings)


class _Samples:
    def __init__(self, stamps_ms, received_ms):
        self.stamp_ns = np.asarray(stamps_ms, dtype=np.int64) * 1_000_000
        self.log_time_ns = (np.asarray(received_ms, dtype=np.float64) * 1e6).astype(np.int64)

    def __len__(self):
        return self.stamp_ns.size


def test_command_outages_follow_the_plants_rule():
    from impact_sim_ros.analysis.loop_figures import command_outages
    ticks = np.arange(400)
    # States every 1 ms of wall time; each answered 0.4 ms later, except states 100..249
    # (the controller dead), and a 70 ms stall of the plant itself after state 300.
    published = ticks + 1000.0
    published[301:] += 70.0
    states = _Samples(ticks, published)
    answered = [k for k in ticks if not 100 <= k < 250]
    commands = _Samples(answered, published[answered] + 0.4)
    outages = command_outages(states, commands, 0.05)
    assert len(outages) == 1, outages
    outage = outages[0]
    # Silent after the command answering state 99 (received at 1099.4 ms); f = 0 from the
    # tick after state 150 (published more than 50 ms after it) to the tick after state 249;
    # from state 250 on its answer is held. The plant's own stall is no outage.
    assert outage['t_start'] == pytest.approx(0.099)
    assert outage['t_end'] == pytest.approx(0.250)
    assert outage['ticks'] == 250 - 150
    assert outage['wall_s'] == pytest.approx(0.1496, abs=1e-6)
    assert not outage['ongoing']
    # None yet at the start: the plant holds 0 until the first command; and dead at the end.
    late = _Samples(answered[60:], published[answered[60:]] + 0.4)
    found = command_outages(states, late, 0.05)
    assert found[0]['t_start'] == 0.0 and found[0]['ticks'] > 0
    dead = _Samples(ticks[:50], published[:50] + 0.4)
    assert command_outages(states, dead, 0.05)[-1]['ongoing']
