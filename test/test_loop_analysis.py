"""
The analysis of the digital loop: the exact check with ``/plant/applied``, delays, hold share.

The logs are ``delayed_run``'s: the core ``Plant`` stepped with the force the plant node's rule
(``CommandFreshness``) picks from the commands answering state k - d, every tick's decision
written as ``/plant/applied``. Figures measured on them (1 kHz, 10 s, the node's start, which
holds the answer to state 0 until the first delayed one comes): case 3 hold share 0.0070 at
d = 1, 0.85 at d = 100 (V(10)/V(0) 0.021), 1.06 at d = 300 (V grows 244x); the start of
``MODEL.md`` (f = 0 while k < d) gives the module docstring's 0.0070, 0.84 and 1.06.

Tolerances used here, and why:

- The planted energy, 1e-9 J: in case 2 before the first impact nothing dissipates, so a
  correct tick's excess is rounding (1e-16 J), and its tolerance is 4e-10 J (the integrator's
  bound at x1 = -0.1 m); 1e-9 J is 2.5 tolerances, and the excess it adds is 1e-9 J to 1e-16.
- Delays in ticks, ``delay_s * rate_hz``: 1e-12 relative (a float product).
- The estimated share of a log without ``/plant/applied`` against the exact one: within 5 %
  (measured 0.001 % for case 3 at d = 1: the candidate that closes each tick's balance best
  is nearly always the command held).
"""

import math

from impact_sim_ros.analysis import analyze, DEGRADED_SHARE, HEALTHY_SHARE, hold_curves, hold_note
from impact_sim_ros.analysis import loop_figures
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC
from impact_sim_ros.model.scenario import preset
from mcap_fixtures import case_run, delayed_run, LEGACY_TOPICS, with_applied, write_log
import numpy as np
import pytest

RATE = 1000.0
DURATION = 10.0
PLANTED = 1e-9  # J
LOOP_KEYS = {
    'source', 'rate_hz', 'ticks', 'fresh_ticks', 'stale_ticks', 'none_ticks', 'fresh_share',
    'unrecorded_ticks', 'command_delay_p50_s', 'command_delay_p99_s', 'command_delay_max_s',
    'command_delay_p50_ticks', 'command_delay_p99_ticks', 'command_delay_max_ticks',
    'hold_work', 'dissipated', 'hold_share', 'hold_share_infinite', 'hold_share_estimated',
    'degraded_share', 'V_change', 'V_grew', 'degraded_by'}


def analyse_run(run, path, **options):
    write_log(path, run, **options)
    return analyze(read_log(str(path)))


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp('loop')


@pytest.fixture(scope='module')
def loops(folder):
    """Case 3 at d = 1 (healthy), 100 (degraded) and 300 (V grows), realtime logs, 10 s."""
    runs, analyses = {}, {}
    for delay in (1, 100, 300):
        # A bound above the delay: the plant holds the delayed commands (the default, 5 ms,
        # would hold f = 0 from d = 6 on).
        runs[delay] = delayed_run(preset(3), DURATION, RATE, delay, max_command_delay=1.0)
        analyses[delay] = analyse_run(runs[delay], folder / f'case3_d{delay}.mcap',
                                      mode='realtime')
    return runs, analyses


@pytest.fixture(scope='module')
def case2():
    """Case 2 at d = 1 for 1 s: no dampers, nothing dissipates before the first impact."""
    return delayed_run(preset(2), 1.0, RATE, 1)


def test_the_fixture_holds_the_command_of_state_k_minus_d(loops):
    runs, _ = loops
    for delay, run in runs.items():
        applied = run.applied
        ticks = np.arange(applied.shape[0])
        assert np.all(applied[:, 2] == APPLIED_FRESH)
        # The node waits for the answer to state 0, then holds it until a delayed one comes.
        answered = np.maximum(ticks - delay, 0)
        np.testing.assert_array_equal(applied[:, 0], run.force[answered])
        np.testing.assert_allclose(applied[:, 1], (ticks - answered) / RATE, rtol=1e-12)
        np.testing.assert_array_equal(run.held_command, answered)


@pytest.mark.parametrize('delay, verdict, causes', [
    (1, 'decrease', []),
    (100, 'degraded', ['hold_share']),
    (300, 'degraded', ['hold_share', 'V_grew']),
])
def test_verdict_of_the_delay(loops, delay, verdict, causes):
    analysis = loops[1][delay]
    loop = analysis.loop
    assert analysis.violation_count == 0, analysis.summary()
    assert analysis.verdict == verdict, analysis.summary()
    assert analysis.ok == (verdict == 'decrease')
    assert loop['degraded_by'] == causes
    # Every tick checked with the force the plant recorded, none by candidates.
    ticks = int(DURATION * RATE)
    assert analysis.log['held_force'] == {'applied': ticks, 'exact': 0, 'held': 0, 'law': 0,
                                          'window': 0}
    assert not loop['hold_share_estimated'] and loop['unrecorded_ticks'] == 0
    assert not any('realtime log' in warning or APPLIED_TOPIC in warning
                   for warning in analysis.warnings), analysis.warnings
    assert loop['source'] == APPLIED_TOPIC and loop['ticks'] == ticks
    assert (loop['fresh_ticks'], loop['stale_ticks'], loop['none_ticks']) == (ticks, 0, 0)
    assert loop['fresh_share'] == 1.0
    np.testing.assert_allclose(
        [loop['command_delay_p50_ticks'], loop['command_delay_p99_ticks'],
         loop['command_delay_max_ticks']], [delay, delay, delay], rtol=1e-12)
    np.testing.assert_allclose(loop['command_delay_max_s'], delay / RATE, rtol=1e-12)
    # The share is the mismatch work over the dissipation, both summed over the ticks.
    checked = np.isfinite(analysis.excess)
    np.testing.assert_allclose(loop['hold_work'], np.sum(analysis.mismatch[checked]),
                               rtol=1e-12)
    np.testing.assert_allclose(loop['dissipated'], np.sum(analysis.dissipated[checked]),
                               rtol=1e-12)
    assert loop['hold_share'] == pytest.approx(loop['hold_work'] / loop['dissipated'])
    assert loop['V_grew'] == (analysis.V_end > analysis.V0)


def test_measured_hold_shares(loops):
    analyses = loops[1]
    shares = {delay: analyses[delay].loop['hold_share'] for delay in analyses}
    assert shares[1] == pytest.approx(0.0070, abs=5e-4)
    assert shares[1] < HEALTHY_SHARE / 5
    assert shares[100] == pytest.approx(0.85, abs=0.02)
    assert shares[300] > 1.0
    assert analyses[300].V_end / analyses[300].V0 > 100.0
    assert analyses[100].V_end / analyses[100].V0 == pytest.approx(0.021, abs=0.002)


@pytest.mark.parametrize('factor, verdict', [(0.99, 'degraded'), (1.01, 'decrease')])
def test_the_hold_share_threshold_is_the_boundary(loops, folder, monkeypatch, factor,
                                                  verdict):
    # The healthy log's own share as the threshold, just below and just above it.
    share = loops[1][1].loop['hold_share']
    monkeypatch.setattr(loop_figures, 'DEGRADED_SHARE', factor * share)
    analysis = analyze(read_log(str(folder / 'case3_d1.mcap')))
    assert analysis.verdict == verdict


@pytest.mark.parametrize('delay, verdict', [(300, 'degraded'), (100, 'decrease')])
def test_growth_of_V_alone_makes_a_loop_degraded(folder, loops, monkeypatch, delay, verdict):
    # With the share rule off, the growth rule alone: at d = 300 V grows (244x), at d = 100 it
    # still falls (to 0.02 V(0)).
    monkeypatch.setattr(loop_figures, 'DEGRADED_SHARE', math.inf)
    analysis = analyze(read_log(str(folder / f'case3_d{delay}.mcap')))
    assert analysis.verdict == verdict
    assert analysis.loop['degraded_by'] == (['V_grew'] if verdict == 'degraded' else [])


def planted_tick(run):
    """Return a copy of ``run`` with PLANTED J in V at t = 0.2 s (the wall rests: x2' = 0)."""
    index = 200
    planted = run.copy()
    assert planted.v2[index] == 0.0 and planted.x2[index] == 0.0
    planted.v2[index] = math.sqrt(PLANTED / planted.scenario.plant.m2)
    return planted, index


def test_a_nanojoule_planted_in_a_realtime_log_is_a_violation(case2, tmp_path):
    reference = analyse_run(case2, tmp_path / 'clean.mcap', mode='realtime')
    assert reference.verdict == 'decrease' and reference.violation_count == 0
    planted, index = planted_tick(case2)
    analysis = analyse_run(planted, tmp_path / 'planted.mcap', mode='realtime')
    assert analysis.verdict == 'violated'
    assert [violation['t'] for violation in analysis.violations] == [0.2]
    added = analysis.excess[index] - reference.excess[index]
    np.testing.assert_allclose(added, PLANTED, rtol=1e-6)
    assert analysis.tolerances[index] < 0.5 * PLANTED
    # Without /plant/applied the candidate check cannot tell: one of the commands the plant
    # can have held explains the nanojoule.
    legacy = analyse_run(planted, tmp_path / 'planted_legacy.mcap', mode='realtime',
                         topics=LEGACY_TOPICS)
    assert legacy.violation_count == 0


def test_stale_and_missing_commands_hold_zero_exactly(tmp_path):
    # No answer to states 500 .. 599: the plant holds the answer to 499 while it is at most
    # 5 ms old (ticks 501 .. 504), then f = 0 (stale, ticks 505 .. 600); tick 601 holds the
    # answer to 600. Without waiting for the first answer, tick 0 has none (f = 0).
    run = delayed_run(preset(2), 1.0, RATE, 1, lost=[(500, 600)], wait_for_first=False)
    code = run.applied[:, 2]
    assert code[0] == APPLIED_NONE
    np.testing.assert_array_equal(np.flatnonzero(code == APPLIED_STALE), np.arange(505, 601))
    assert np.all(run.applied[code != APPLIED_FRESH, 0] == 0.0)
    analysis = analyse_run(run, tmp_path / 'stale.mcap', mode='realtime')
    assert analysis.violation_count == 0, analysis.summary()
    loop = analysis.loop
    assert (loop['fresh_ticks'], loop['stale_ticks'], loop['none_ticks']) == (903, 96, 1)
    assert loop['fresh_share'] == pytest.approx(0.903)
    # Delays over the 999 ticks with a command: 1 ms but at 501 .. 600 (2 .. 101 ms).
    np.testing.assert_allclose([loop['command_delay_p50_ticks'], loop['command_delay_p99_ticks'],
                                loop['command_delay_max_ticks']], [1.0, 92.0, 101.0],
                               rtol=1e-12)
    # Case 2 has Kv = Kf = 0: with f = 0 held, M_k = Kp (x1(k+1)^2 - x1(k)^2) exactly.
    stale = np.arange(505, 601)
    Kp = run.scenario.gains.Kp
    np.testing.assert_allclose(analysis.mismatch[stale + 1],
                               Kp * (run.x1[stale + 1] ** 2 - run.x1[stale] ** 2),
                               rtol=1e-9, atol=1e-18)
    # A log claiming the old command was held on would be no valid run.
    claimed = run.copy()
    claimed.applied[stale] = np.column_stack([
        np.full(stale.size, run.force[499]), run.applied[stale, 1],
        np.full(stale.size, float(APPLIED_FRESH))])
    wrong = analyse_run(claimed, tmp_path / 'claimed.mcap', mode='realtime')
    assert wrong.verdict == 'violated'
    assert all(0.505 <= violation['t'] <= 0.601 for violation in wrong.violations)


def test_realtime_log_without_applied_keeps_the_candidate_rule(loops, folder):
    run = loops[0][1]
    legacy = analyse_run(run, folder / 'case3_d1_legacy.mcap', mode='realtime',
                         topics=LEGACY_TOPICS)
    assert legacy.verdict == 'decrease' and legacy.violation_count == 0
    warning = [text for text in legacy.warnings if 'realtime log' in text]
    assert len(warning) == 1
    assert APPLIED_TOPIC in warning[0] and 'estimate' in warning[0]
    loop = legacy.loop
    assert loop['source'] is None and loop['fresh_share'] is None
    assert loop['command_delay_p99_ticks'] is None and loop['command_delay_max_s'] is None
    assert loop['hold_share_estimated']
    ticks = int(DURATION * RATE)
    assert legacy.log['held_force']['window'] == ticks == loop['unrecorded_ticks']
    assert loop['hold_share'] == pytest.approx(loops[1][1].loop['hold_share'], rel=0.05)
    assert 'no command delay figures' in legacy.summary()
    assert 'estimated' in legacy.summary()


def test_lockstep_logs_with_and_without_applied_agree(tmp_path):
    run = case_run(3, 5.0)
    old = analyse_run(run, tmp_path / 'lockstep.mcap')
    new = analyse_run(with_applied(run), tmp_path / 'lockstep_applied.mcap')
    assert old.verdict == new.verdict == 'decrease'
    np.testing.assert_array_equal(old.excess, new.excess)
    np.testing.assert_array_equal(old.tolerances, new.tolerances)
    assert old.loop['source'] == 'lockstep commands'
    assert new.loop['source'] == APPLIED_TOPIC
    ticks = len(run) - 1
    assert old.log['held_force']['exact'] == ticks == new.log['held_force']['applied']
    for analysis in (old, new):
        loop = analysis.loop
        assert loop['fresh_share'] == 1.0 and loop['fresh_ticks'] == ticks
        assert loop['command_delay_max_ticks'] == 0.0
        assert loop['hold_share'] == new.loop['hold_share'] < HEALTHY_SHARE / 10


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_ticks_without_applied_fall_back_and_are_counted(case2, tmp_path, mode):
    # The applied messages of the first 500 ticks only; the planted tick lies among them.
    run = case2 if mode == 'realtime' else with_applied(case_run(2, 1.0))
    planted, index = planted_tick(run)
    planted = planted.copy(applied=planted.applied[:500])
    analysis = analyse_run(planted, tmp_path / 'partial.mcap', mode=mode)
    counts = analysis.log['held_force']
    rest = len(run) - 1 - 500
    assert counts['applied'] == 500
    assert counts['window' if mode == 'realtime' else 'exact'] == rest
    assert any(f'{rest} tick(s) without a {APPLIED_TOPIC} message' in warning
               for warning in analysis.warnings), analysis.warnings
    assert analysis.loop['hold_share_estimated'] == (mode == 'realtime')
    assert [violation['t'] for violation in analysis.violations] == [index / RATE]


def test_degraded_figures_in_json_and_summary(loops):
    analysis = loops[1][100]
    data = analysis.to_json()
    assert data['verdict'] == 'degraded'
    loop = data['loop']
    assert LOOP_KEYS <= set(loop)
    assert loop['degraded_share'] == DEGRADED_SHARE == 0.25
    assert loop['hold_share'] == pytest.approx(analysis.loop['hold_share'])
    summary = analysis.summary()
    assert 'verdict:        DEGRADED' in summary
    assert f'hold share {loop["hold_share"]:.3g} > 0.25' in summary
    assert 'command delay p50 100, p99 100, max 100 tick(s) (100, 100, 100 ms)' in summary
    assert 'fresh 100% of 10000 tick(s)' in summary
    assert any(reason.startswith('hold share') for reason in data['reasons'])


def test_an_infinite_share_is_degraded_and_said_so(tmp_path):
    # Case 1 has nothing that dissipates: whatever the hold puts in, V keeps.
    analysis = analyse_run(with_applied(case_run(1, 2.0)), tmp_path / 'case1.mcap')
    loop = analysis.loop
    assert analysis.verdict == 'degraded' and loop['dissipated'] == 0.0
    assert loop['hold_share'] == math.inf and loop['hold_share_infinite']
    assert analysis.to_json()['loop']['hold_share'] is None
    assert 'hold share inf' in analysis.summary()
    assert loop['degraded_by'] == ['hold_share', 'V_grew']


def test_hold_curves_end_at_the_sums(loops):
    analysis = loops[1][100]
    curves = dict(hold_curves(analysis))
    work = curves['hold work (running sum)']
    taken = curves['dissipated (running sum)']
    assert work.shape == taken.shape == analysis.t.shape
    np.testing.assert_allclose([work[-1], taken[-1]],
                               [analysis.loop['hold_work'], analysis.loop['dissipated']],
                               rtol=1e-9)
    note = hold_note(analysis)
    assert 'verdict degraded' in note and 'hold share 0.85' in note


@pytest.mark.parametrize('lost, expected', [
    # No answer to states 500 .. 599: f = 0 from tick 505 (the answer to 499 gone stale) to
    # tick 600, whose answer is held from tick 601 on. The outage runs from the state the last
    # held command answered (499) to the first fresh tick.
    ([(500, 600)], [(0.499, 0.601, 96)]),
    # Three answers lost: stale for a tick or two, no silent controller.
    ([(500, 503)], []),
    # None after 800: ongoing at the end of the log.
    ([(800, 1001)], [(0.799, 1.0, 195)]),
], ids=['silent-100-ms', 'three-lost', 'dead-at-the-end'])
def test_controller_outages_come_from_the_applied_codes(tmp_path, lost, expected):
    run = delayed_run(preset(2), 1.0, RATE, 1, lost=lost)
    analysis = analyse_run(run, tmp_path / 'outages.mcap', mode='realtime')
    found = [(outage['t_start'], outage['t_end'], outage['ticks'])
             for outage in analysis.command_outages]
    assert len(found) == len(expected), analysis.command_outages
    for (start, end, ticks), (start0, end0, ticks0) in zip(found, expected):
        assert (start, end, ticks) == (pytest.approx(start0), pytest.approx(end0), ticks0)
    if expected:
        outage = analysis.command_outages[0]
        assert outage['ongoing'] == (lost[0][1] > 1000)
        assert outage['wall_s'] > 0.05
        assert f'controller silent: t = {outage["t_start"]:.6g} s' in analysis.summary()
