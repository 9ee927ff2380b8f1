"""
The logs in ``test/data/``: recorded by this package's nodes, analysed, checked against the core.

Each ``caseN-lockstep.mcap`` is what ``make test-data`` records: ``impact-sim run --case N
--mode lockstep --duration 2.5`` (recorder, plant and controller as separate processes over
DDS), the run folder's ``recording.mcap``. Lockstep makes the recorded states the core's
sampled-control simulation of the same case at the same rate, so the log's analysis can be held
to the exact contact events of ``simulate``: the number of impacts, their times, the measured
e (from the sampled log) against the exact one, e predicted by (A15) from the approach velocity,
and V(end)/V(0).

If a preset or the recorder's layout changes, ``test_log_was_recorded_from_the_preset`` fails
first: re-record with ``make test-data``.
"""

import json
import os

from impact_sim_ros.analysis import analyze
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.cli.main import main
from impact_sim_ros.contract import COMMAND_TOPIC, STATE_TOPIC
from impact_sim_ros.model.restitution import restitution_coefficient
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
import numpy as np
import pytest

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data')
CASES = (2, 3, 5)
RATE = 1000.0
DURATION = 2.5
STATE_VARIABLES = ('x1', 'v1', 'x2', 'v2', 'fw')
REGENERATE = 'regenerate the logs with `make test-data`'
EPS = float(np.finfo(float).eps)
ULPS_ACROSS_MACHINES = 16


def log_path(case: int) -> str:
    return os.path.join(DATA, f'case{case}-lockstep.mcap')


@pytest.fixture(scope='module', params=CASES, ids=[f'case{case}' for case in CASES])
def recorded(request):
    case = request.param
    log = read_log(log_path(case))
    reference = simulate(preset(case), duration=DURATION, control='sampled', sample_rate=RATE)
    return case, log, analyze(log), reference


def _exact_impacts(reference):
    """(start, end or None, approach u', rebound -u' or None) of each contact of ``reference``."""
    impacts = []
    for event in reference.events:
        x1, v1, x2, v2 = event.state
        if event.entering:
            impacts.append([event.t, None, v1 - v2, None])
        elif impacts:
            impacts[-1][1] = event.t
            impacts[-1][3] = -(v1 - v2)
    return impacts


def test_log_was_recorded_from_the_preset(recorded):
    case, log, _, _ = recorded
    assert log.profile == 'ros2'
    assert log.library.startswith('impact_sim_ros recorder')
    assert not log.truncated and log.warnings == []
    recorded_values = log.parameters.initial
    expected = {f'{node}.{name}': value
                for node, section in preset(case).to_ros_parameters().items()
                for name, value in section['ros__parameters'].items()}
    expected.update({'plant.mode': 'lockstep', 'plant.rate_hz': RATE, 'plant.duration': DURATION})
    differing = {key: (recorded_values.get(key), value) for key, value in expected.items()
                 if recorded_values.get(key) != value}
    assert not differing, f'log parameters differ from preset({case}) (log, preset): ' \
                          f'{differing}; {REGENERATE}'
    assert log.parameters.changes == []


def test_every_tick_is_recorded_once(recorded):
    _, log, _, reference = recorded
    ticks = reference.t.size
    assert log.counts[STATE_TOPIC] == ticks
    assert len(log.states) == ticks
    # One command per state; the answer to the last state may miss the recording, which the
    # run stops as soon as the plant has published it.
    commands = log.counts[COMMAND_TOPIC]
    assert commands in (ticks - 1, ticks)
    np.testing.assert_array_equal(log.commands.stamp_ns, log.states.stamp_ns[:commands])
    np.testing.assert_array_equal(np.diff(log.states.stamp_ns), 1_000_000)


def test_states_are_the_core_sampled_simulation(recorded):
    _, log, _, reference = recorded
    np.testing.assert_allclose(log.states.t, reference.t, rtol=0.0, atol=1e-12)
    # Recorded on another machine: equal but for the last bits (test/data/README.md).
    for name in STATE_VARIABLES:
        recorded, simulated = getattr(log.states, name), getattr(reference, name)
        bound = ULPS_ACROSS_MACHINES * EPS * np.max(np.abs(simulated))
        np.testing.assert_allclose(recorded, simulated, rtol=0.0, atol=bound, err_msg=name)
        assert np.count_nonzero(recorded != simulated) <= 0.05 * len(simulated), name
    # The command of tick k is the force the core held from t_k on.
    answered = len(log.commands)
    bound = ULPS_ACROSS_MACHINES * EPS * np.max(np.abs(reference.f))
    np.testing.assert_allclose(log.commands.f, reference.f[:answered], rtol=0.0, atol=bound)


def test_verdict_and_convergence_match_the_core(recorded):
    case, _, analysis, reference = recorded
    assert analysis.verdict == 'decrease', analysis.reasons
    assert analysis.violations == []
    np.testing.assert_allclose(analysis.V0, reference.V[0], rtol=1e-12)
    np.testing.assert_allclose(analysis.V_end / analysis.V0, reference.V[-1] / reference.V[0],
                               rtol=1e-9)
    assert analysis.V_end / analysis.V0 < 0.35
    # Case 5 pushes (xd = 0.3 m) and stays in contact from 1.18 s on; case 2's fourth contact
    # is still going on at the end of the log.
    since = reference.permanent_contact_since
    convergence = analysis.convergence
    assert (since is not None) == (case in (2, 5))
    assert convergence['last_contact_ongoing'] == (since is not None)
    if since is not None:
        assert convergence['permanent_contact_since'] == pytest.approx(since, abs=1e-6)
    else:
        assert convergence['permanent_contact_since'] is None


def test_impacts_match_the_exact_contact_events(recorded):
    case, _, analysis, reference = recorded
    exact = _exact_impacts(reference)
    assert len(analysis.impacts) == len(exact) == len(reference.contact_intervals)
    assert len(exact) >= 3
    p = preset(case).plant.p
    for impact, (start, end, approach, rebound) in zip(analysis.impacts, exact):
        # Hermite interpolation between 1 ms samples against the located events.
        assert impact.t_start == pytest.approx(start, abs=1e-6)
        assert impact.v_approach == pytest.approx(approach, rel=1e-4)
        # (A15) for the measured approach velocity.
        assert impact.e_predicted == pytest.approx(
            restitution_coefficient(p, impact.v_approach), rel=1e-12)
        if end is None:
            assert impact.ongoing and impact.e_measured is None
            continue
        assert impact.t_end == pytest.approx(end, abs=1e-6)
        assert impact.e_measured == pytest.approx(rebound / approach, rel=1e-4)
        # (A15) is for free masses; in the loop the springs and the controller act during the
        # ~0.1 s contacts (MODEL.md). Without damping (case 2) the contact loss is nearly all
        # there is and e stays close to (A15); with damping (cases 3, 5) e lies well below it.
        if case == 2:
            assert impact.e_measured == pytest.approx(impact.e_predicted, abs=0.01)
        else:
            assert 0.5 < impact.e_measured < impact.e_predicted - 0.1
        assert impact.dV < 0.0


@pytest.mark.parametrize('case', CASES)
def test_analyze_command_on_a_recorded_log(case, tmp_path, capsys):
    report = tmp_path / 'analysis.json'
    assert main(['analyze', log_path(case), '--json', str(report)]) == 0
    out = capsys.readouterr().out
    assert 'V decreases' in out
    document = json.loads(report.read_text())
    assert document['verdict'] == 'decrease'
    assert document['samples'] == round(DURATION * RATE) + 1
    assert len(document['impacts']) == len(analyze(read_log(log_path(case))).impacts)
