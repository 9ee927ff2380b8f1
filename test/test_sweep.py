"""The sweep engine without Dask: grid, points, metrics, table, summary and heatmaps."""

import ctypes
import dataclasses
import json
import math
import resource

from hypothesis import given, settings, strategies
from impact_sim_ros.analysis import analyze
from impact_sim_ros.analysis.decrease import check_decrease, settle_time
from impact_sim_ros.analysis.loop_figures import DEGRADED_SHARE
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.bag.writer import McapRecording
from impact_sim_ros.contract import (
    APPLIED_TOPIC, COMMAND_TOPIC, PARAMETERS_METADATA, STATE_TOPIC, TOPIC_TYPES)
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
from impact_sim_ros.plotting.heatmap import draw_heatmap
from impact_sim_ros.sweeps import points as points_module
from impact_sim_ros.sweeps.grid import (
    apply, Axis, base_value, check_loop_axes, Grid, LOOP, loop_values, PARAMETERS, parse_axis)
from impact_sim_ros.sweeps.metrics import metric, METRIC_NAMES
from impact_sim_ros.sweeps.metrics import trajectory_metrics
from impact_sim_ros.sweeps.points import evaluate_batch, evaluate_point, Settings, SweepSpec
from impact_sim_ros.sweeps.runner import BatchSizer, serial_batches
from impact_sim_ros.sweeps.slices import HeatmapCollector, slice_indices
from impact_sim_ros.sweeps.summary import boundary_lines, SummaryCollector, write_summary
from impact_sim_ros.sweeps.table import format_cell, read_table, TableWriter
from mcap_fixtures import (
    applied_payloads, command_payloads, delayed_run, parameters_metadata, state_payloads,
    WALL_START_NS)
import numpy as np
from PIL import Image
import pytest


def small_spec(*axes, duration=1.0, control='continuous', rate=1000.0, case=3):
    return SweepSpec(base=preset(case), grid=Grid(tuple(parse_axis(text) for text in axes)),
                     settings=Settings(duration=duration, control=control, rate=rate))


# -- grid --------------------------------------------------------------------------------------

def test_axis_values_are_linspace_and_the_spec_round_trips():
    axis = parse_axis('Kv=0:6:4')
    assert axis.values == (0.0, 2.0, 4.0, 6.0)
    assert axis.unit == 'N s/m' and axis.label == 'Kv [N s/m]'
    assert parse_axis(axis.spec()) == axis
    single = parse_axis('p=0.25:9:1')
    assert single.values == (0.25,)
    odd = parse_axis('p=0.1:0.7:4')
    assert odd.values == tuple(np.linspace(0.1, 0.7, 4).tolist())
    assert odd.position(0.3) == 1  # linspace gives 0.30000000000000004


@pytest.mark.parametrize('text, fragment', [
    ('Kx=0:1:4', "unknown parameter 'Kx'; valid: m1, k1"),
    ('Kv=0:1', 'three fields after ='),
    ('Kv0:1:4', 'expected NAME=START:STOP:COUNT'),
    ('=0:1:4', 'expected NAME=START:STOP:COUNT'),
    ('Kv=a:1:4', "START 'a' is not a number"),
    ('Kv=0:inf:4', "STOP 'inf' must be finite"),
    ('Kv=0:1:nan', "COUNT 'nan' must be an integer >= 1"),
    ('Kv=0:1:0', 'COUNT 0 must be an integer >= 1'),
    ('Kv=0:1:2.5', "COUNT '2.5' must be an integer >= 1"),
])
def test_parse_axis_names_what_is_wrong(text, fragment):
    with pytest.raises(ValueError) as caught:
        parse_axis(text)
    assert fragment in str(caught.value)


def test_every_parameter_can_be_an_axis_and_has_a_unit():
    base = preset(5)
    physical = [name for name, parameter in PARAMETERS.items() if parameter.section != LOOP]
    assert set(PARAMETERS) - set(physical) == {'rate', 'delay'}
    for name, parameter in PARAMETERS.items():
        assert parameter.unit
        if name not in physical:
            continue
        value = base_value(base, name)
        changed = apply(base, {name: value + 1.0})
        assert base_value(changed, name) == value + 1.0
        others = [other for other in physical if other != name]
        assert all(base_value(changed, other) == base_value(base, other) for other in others)


def test_apply_reports_the_field_and_its_rule():
    with pytest.raises(ValueError, match=r'm1 = -1.0 must be > 0'):
        apply(preset(3), {'m1': -1.0, 'Kv': 2.0})
    with pytest.raises(ValueError, match=r'p = -0.5 must be >= 0'):
        apply(preset(3), {'p': -0.5})


def test_grid_rules():
    kv, p = parse_axis('Kv=0:1:2'), parse_axis('p=0:1:3')
    with pytest.raises(ValueError, match='at least 2 axes'):
        Grid((kv,))
    with pytest.raises(ValueError, match='Kv given as more than one axis'):
        Grid((kv, parse_axis('Kv=2:3:2')))
    with pytest.raises(ValueError, match='at most 10000000'):
        Grid((Axis('Kv', 0.0, 1.0, 10_000), Axis('p', 0.0, 1.0, 1001)))
    grid = Grid((kv, p))
    with pytest.raises(ValueError, match="'H' is no axis of the grid"):
        grid.axis('H')
    with pytest.raises(IndexError):
        grid.indices(6)


def test_points_are_row_major_last_axis_fastest():
    grid = Grid((parse_axis('Kv=0:1:2'), parse_axis('p=0:2:3')))
    assert [grid.values(index) for index in range(grid.size)] == [
        (0.0, 0.0), (0.0, 1.0), (0.0, 2.0), (1.0, 0.0), (1.0, 1.0), (1.0, 2.0)]


@settings(max_examples=60, deadline=None)
@given(strategies.lists(strategies.integers(1, 5), min_size=2, max_size=4), strategies.data())
def test_index_and_indices_are_inverse(counts, data):
    names = list(PARAMETERS)[:len(counts)]
    grid = Grid(tuple(Axis(name, 0.0, 1.0, count) for name, count in zip(names, counts)))
    index = data.draw(strategies.integers(0, grid.size - 1))
    assert grid.index(grid.indices(index)) == index
    assert grid.indices(index) == tuple(np.unravel_index(index, grid.shape))


# -- points and metrics ------------------------------------------------------------------------

def test_invalid_point_is_a_row_with_its_error():
    spec = small_spec('Kv=1:3:2', 'p=-0.5:0.5:2', duration=0.5)
    row = dict(zip(spec.columns, evaluate_point(spec, 0)))
    assert row['status'] == 'invalid'
    assert row['error'] == 'p = -0.5 must be >= 0'
    assert all(row[name] is None for name in METRIC_NAMES)
    good = dict(zip(spec.columns, evaluate_point(spec, 1)))
    assert good['status'] == 'ok' and good['error'] == '' and good['verdict'] == 'decrease'


def test_point_whose_simulation_raises_is_recorded_as_failed(monkeypatch):
    spec = small_spec('Kv=1:3:2', 'p=0:1:2', duration=0.5)

    def broken(spec, scenario):
        raise FloatingPointError('the integrator gave up')
    monkeypatch.setattr(points_module, 'simulate_point', broken)
    batch = evaluate_batch(spec, 0, 4)
    assert [row[spec.columns.index('status')] for row in batch.rows] == ['failed'] * 4
    assert batch.rows[0][spec.columns.index('error')] == (
        'FloatingPointError: the integrator gave up')
    assert (batch.start, batch.stop) == (0, 4) and batch.seconds >= 0.0


def _minor_faults_of_point_sized_arrays(rounds: int, arrays: int) -> int:
    """Return the page faults of allocating and freeing ``arrays`` 20001-sample arrays."""
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        held = [np.ones(20001) for _ in range(arrays)]
        del held
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), 'mallopt'), reason='not glibc')
def test_point_loop_keeps_the_memory_of_its_arrays():
    # glibc's default maps or trims such arrays afresh: 100 rounds of 20 fault ~55000 pages.
    # Kept, only the first round faults its 20 x 40 pages in.
    points_module.keep_memory()
    pages = 20 * 20001 * 8 // resource.getpagesize()
    assert _minor_faults_of_point_sized_arrays(100, 20) < 3 * pages


def test_point_row_matches_a_direct_simulation():
    spec = small_spec('Kv=1:3:2', 'p=0.1:1:2', duration=2.0)
    row = dict(zip(spec.columns, evaluate_point(spec, 2)))  # Kv = 3, p = 0.1: case 3 itself
    result = simulate(preset(3), duration=2.0, output_rate=1000.0)
    assert (row['Kv'], row['p']) == (3.0, 0.1)
    assert row['V0'] == float(result.V[0]) and row['V_end'] == float(result.V[-1])
    assert row['peak_force'] == float(np.max(result.fw))
    assert row['impacts'] == sum(1 for interval in result.contact_intervals if interval.start > 0)


@pytest.mark.parametrize('case', [2, 3, 4, 5])
def test_dissipated_energies_close_the_balance(case):
    # No contact of Table 1 ends by the velocity condition, so V(0) - V(end) is all in the two.
    result = simulate(preset(case), duration=20.0, output_rate=1000.0)
    values = trajectory_metrics(result)
    drop = values['V0'] - values['V_end']
    assert abs(drop - values['E_contact'] - values['E_damping']) < 1e-4 * values['V0']
    assert values['contact_share'] == pytest.approx(
        values['E_contact'] / (values['E_contact'] + values['E_damping']))
    if case == 2:  # c1 = c2 = Kv = 0: the collisions dissipate everything
        assert values['E_damping'] == 0.0 and values['contact_share'] == 1.0


def test_elastic_contact_dissipates_nothing_in_contact():
    scenario = apply(preset(3), {'p': 0.0})
    values = trajectory_metrics(simulate(scenario, duration=5.0, output_rate=1000.0))
    assert values['E_contact'] == 0.0 and values['E_damping'] > 0.0


def test_sampled_control_verdict_accounts_for_the_held_force():
    # Case 2 under a zero-order hold gains energy between impacts: a plain decrease check of
    # V flags it, the held-force check of the log analysis explains it.
    result = simulate(preset(2), duration=2.0, control='sampled', sample_rate=200.0,
                      output_rate=200.0)
    assert check_decrease(result.t, result.V).verdict == 'violated'
    values = trajectory_metrics(result)
    assert values['verdict'] == 'decrease'
    assert values['max_increase'] > 0.0


def test_sampled_control_without_dissipation_is_degraded():
    # Case 1 dissipates nothing: the zero-order hold's work, small as it is, is all V gets, and
    # V grows. A loop the analysis calls degraded; the sweep names it so.
    result = simulate(preset(1), duration=2.0, control='sampled', sample_rate=1000.0,
                      output_rate=1000.0)
    values = trajectory_metrics(result)
    assert values['verdict'] == 'degraded'
    assert values['V_ratio'] > 1.0
    assert 'degraded' in metric('verdict').categories
    # Case 3 at the same rate is not.
    healthy = simulate(preset(3), duration=2.0, control='sampled', sample_rate=1000.0,
                       output_rate=1000.0)
    assert trajectory_metrics(healthy)['verdict'] == 'decrease'


def test_sweep_in_sampled_control_samples_at_the_controller_rate():
    spec = small_spec('Kv=3:3:1', 'p=0.1:0.1:1', duration=1.0, control='sampled', rate=250.0)
    row = dict(zip(spec.columns, evaluate_point(spec, 0)))
    result = simulate(preset(3), duration=1.0, control='sampled', sample_rate=250.0,
                      output_rate=250.0)
    assert row['V_end'] == float(result.V[-1]) and row['verdict'] == 'decrease'


def test_verdicts_without_and_with_a_diverging_v():
    base = preset(3)
    undefined = trajectory_metrics(simulate(apply(base, {'Kp': -20.0}), 1.0))
    assert undefined['verdict'] == 'undefined'
    assert undefined['V0'] is None and undefined['max_increase'] is None
    assert undefined['violated_conditions'] == 'k1 + Kp > 0 (13)'
    unstable = trajectory_metrics(simulate(apply(base, {'Kv': -5.0}), 2.0))
    assert unstable['verdict'] == 'violated' and unstable['max_increase'] > 0.0
    assert unstable['V_ratio'] > 1.0
    assert unstable['violated_conditions'] == 'c1 + Kv >= 0 (15)'


def test_diverged_state_is_its_own_verdict():
    result = simulate(preset(3), duration=1.0, output_rate=1000.0)
    V = result.V.copy()
    V[700:] = np.inf
    values = trajectory_metrics(dataclasses.replace(result, V=V))
    assert values['verdict'] == 'diverged'
    assert values['max_increase'] == math.inf and values['t_max_increase'] == 0.7


def test_settle_time():
    t = np.arange(6.0)
    assert settle_time(t, np.array([1.0, 0.5, 1e-4, 2e-3, 1e-4, 1e-5])) == 4.0
    assert settle_time(t, np.array([1.0, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])) == 1.0
    assert settle_time(t, np.array([1.0, 1e-4, 1e-4, 1e-4, 1e-4, 0.1])) is None
    assert settle_time(t, np.zeros(6)) is None


# -- table -------------------------------------------------------------------------------------

def test_cells_round_trip_exactly():
    assert format_cell(None) == '' and format_cell(math.nan) == ''
    assert format_cell(math.inf) == 'inf' and format_cell(np.int64(3)) == '3'
    assert format_cell(np.float64(0.1)) == '0.1'
    for value in (0.1, 1e-300, 2.0 / 3.0, -5e-324, 123456789.123):
        assert float(format_cell(value)) == value


def test_table_is_written_in_order_and_read_back(tmp_path):
    path = str(tmp_path / 'table.csv')
    with TableWriter(path, ('index', 'a', 'error')) as writer:
        writer.write([(0, 0.5, ''), (1, None, 'x, "quoted"')])
        with pytest.raises(ValueError, match='point 3 out of order: expected point 2'):
            writer.write([(3, 1.0, '')])
        with pytest.raises(ValueError, match='row of 2 cells for 3 columns'):
            writer.write([(2, 1.0)])
    header, rows = read_table(path)
    assert header == ['index', 'a', 'error']
    assert rows == [{'index': '0', 'a': '0.5', 'error': ''},
                    {'index': '1', 'a': '', 'error': 'x, "quoted"'}]


# -- batches -----------------------------------------------------------------------------------

def test_batch_sizer_targets_a_second_and_shares_the_end():
    sizer = BatchSizer(threads=2)
    assert sizer.size(100) == 1  # nothing measured yet
    sizer.observe(points_module.Batch(0, 10, (), 0.5))  # 50 ms per point
    assert sizer.size(1000) == 20
    assert sizer.size(30) == 15  # an even share of what is left per thread
    assert sizer.size(1) == 1
    assert BatchSizer(threads=4, batch_size=7).size(5) == 5
    with pytest.raises(ValueError, match='batch_size = 0 must be >= 1'):
        BatchSizer(threads=1, batch_size=0)


@pytest.mark.parametrize('threads, remaining, end', [
    (2, 1000, False),  # 20-point batches of a 50 ms point: the target sizes them
    (2, 39, False),  # a share of 20 per thread: still the target's size
    (2, 38, True),  # a share of 19: a batch of the end
    (2, 1, True),
    (1, 19, True),
    (1, 20, False),
])
def test_batch_sizer_knows_the_batches_of_the_end(threads, remaining, end):
    sizer = BatchSizer(threads=threads)
    assert not sizer.at_the_end(remaining)  # single points until one is measured
    sizer.observe(points_module.Batch(0, 10, (), 0.5))  # 50 ms per point
    assert sizer.at_the_end(remaining) == end
    assert sizer.at_the_end(remaining) == (sizer.size(remaining) < 20)
    assert not BatchSizer(threads=threads, batch_size=7).at_the_end(remaining)


def test_batches_give_the_same_rows_whatever_their_size():
    spec = small_spec('Kv=0:6:3', 'p=0:1:2', duration=0.5)
    one = [row for batch in serial_batches(spec, 1) for row in batch.rows]
    four = [row for batch in serial_batches(spec, 4) for row in batch.rows]
    assert one == four and [row[0] for row in one] == list(range(6))


# -- summary and heatmaps ----------------------------------------------------------------------

def _row(spec, index, status='ok', **values):
    cells = dict.fromkeys(spec.columns)
    cells.update(index=index, status=status, error='', **values)
    cells.update(zip(spec.grid.names, spec.grid.values(index)))
    return tuple(cells[name] for name in spec.columns)


def test_summary_best_points_are_stable_ones(tmp_path):
    spec = small_spec('Kv=0:1:2', 'p=0:1:2')
    summary = SummaryCollector(spec)
    summary.add(_row(spec, 0, verdict='violated', V_ratio=1e-9, settle_time=0.1))
    summary.add(_row(spec, 1, verdict='decrease', V_ratio=0.5, settle_time=3.0))
    # A degraded point (the sampled loop undoes the damping) is no best point either.
    summary.add(_row(spec, 2, verdict='degraded', V_ratio=0.1, settle_time=math.inf))
    summary.add(_row(spec, 3, status='invalid'))
    result = summary.to_json(status='complete', wall_time=2.0, cluster='test', files=[])
    assert result['counts'] == {'points': 4, 'done': 4, 'ok': 3, 'invalid': 1, 'failed': 0}
    assert result['verdicts'] == {'decrease': 1, 'degraded': 1, 'violated': 1}
    assert result['best']['V_ratio'] == {'value': 0.5, 'index': 1,
                                         'parameters': {'Kv': 0.0, 'p': 1.0}}
    assert result['range']['V_ratio']['min']['index'] == 0
    assert result['range']['settle_time']['max'] == {
        'value': None, 'index': 2, 'parameters': {'Kv': 1.0, 'p': 0.0}}
    assert result['points_per_second'] == 2.0
    path = tmp_path / 'summary.json'
    write_summary(str(path), result)
    assert json.loads(path.read_text())['best']['settle_time']['index'] == 1


def test_heatmap_slices_hold_the_other_axes():
    spec = small_spec('Kv=0:1:2', 'p=0:1:3', 'Kf=0:2:3')
    held = slice_indices(spec.grid, {'Kf': 1.0})
    assert held == {'Kv': 0, 'p': 0, 'Kf': 1}
    collector = HeatmapCollector(spec.grid, spec.columns, ['V_ratio', 'verdict'], held)
    for index in range(spec.size):
        status = 'invalid' if index == 4 else 'ok'
        collector.add(_row(spec, index, status=status, V_ratio=float(index), verdict='decrease'))
    shapes = [collector.values[number, 'V_ratio'].shape for number in range(3)]
    assert shapes == [(3, 2), (3, 2), (3, 3)]  # (Kv, p), (Kv, Kf), (p, Kf)
    kv_p = collector.values[0, 'V_ratio']
    # Kf held at index 1: points 1, 4, 7 (Kv = 0) and 10, 13, 16 (Kv = 1).
    np.testing.assert_array_equal(kv_p, [[1.0, 10.0], [4.0, 13.0], [7.0, 16.0]])
    np.testing.assert_array_equal(collector.errors[0], [[False, False], [True, False],
                                                        [False, False]])
    np.testing.assert_array_equal(collector.values[0, 'verdict'], np.zeros((3, 2)))
    assert collector.held_text(0) == 'Kf = 1 s/m'
    with pytest.raises(ValueError, match=r'Kf = 0.5 is not on the axis; its values are 0, 1, 2'):
        slice_indices(spec.grid, {'Kf': 0.5})


@pytest.mark.parametrize('name', ['V_ratio', 'verdict', 'settle_time'])
def test_heatmap_png_has_the_grid_shape(tmp_path, name):
    x, y = parse_axis('Kv=0:6:4'), parse_axis('p=0:1:3')
    values = np.arange(12.0).reshape(3, 4) % 4 + 1.0
    values[0, 0] = np.nan
    values[2, 3] = np.inf
    errors = np.zeros((3, 4), dtype=bool)
    errors[1, 2] = True
    path = tmp_path / f'{name}.png'
    draw_heatmap(str(path), metric(name), x, y, np.minimum(values, 3.0) if name == 'verdict'
                 else values, errors, 'Kf = 0 s/m')
    with Image.open(path) as image:
        assert image.format == 'PNG' and image.size == (800, 650)
        assert image.text['shape'] == '3x4'
        assert image.text['x axis'] == 'Kv=0.0:6.0:4' and image.text['y axis'] == 'p=0.0:1.0:3'
    with pytest.raises(ValueError, match=r'values of shape \(4, 3\) for a 3 x 4 grid'):
        draw_heatmap(str(path), metric(name), x, y, values.T, errors.T)


# -- the digital loop's axes: rate and delay ---------------------------------------------------

def test_rate_and_delay_axes_parse_with_their_units():
    rate, delay = parse_axis('rate=100:2000:20'), parse_axis('delay=0:10:11')
    assert (rate.label, rate.values[0], rate.values[-1], rate.count) == (
        'rate [Hz]', 100.0, 2000.0, 20)
    assert delay.label == 'delay [ticks]' and delay.values == tuple(map(float, range(11)))
    assert loop_values(Grid((delay, rate)), (3.0, 250.0), 1000.0) == (250.0, 3)
    assert loop_values(Grid.parse(['Kv=0:1:2', 'p=0:1:2']), (1.0, 0.0), 500.0) == (500.0, 0)


@pytest.mark.parametrize('axes, control, rate_given, message', [
    (['rate=100:200:2', 'H=1e3:1e4:2'], 'continuous', False,
     r'rate axis: the rate of the digital loop needs sampled control \(--control sampled\)'),
    (['Kv=0:3:2', 'delay=0:2:3'], 'continuous', False,
     r'delay axis: the delay of the digital loop needs sampled control'),
    (['Kv=0:3:2', 'delay=0:1:3'], 'sampled', False,
     r'delay axis: delay = 0.5 must be a whole number of ticks >= 0'),
    (['Kv=0:3:2', 'delay=-2:2:5'], 'sampled', False,
     r'delay axis: delay = -2.0 must be a whole number of ticks >= 0'),
    (['rate=0:200:3', 'H=1e3:1e4:2'], 'sampled', False, r'rate axis: rate = 0.0 Hz must be > 0'),
    (['rate=100:200:2', 'H=1e3:1e4:2'], 'sampled', True,
     r'rate axis: give the controller rate either as an axis or as --rate, not both'),
])
def test_loop_axes_break_their_rules_with_a_clear_error(axes, control, rate_given, message):
    grid = Grid.parse(axes)
    with pytest.raises(ParameterError, match=message):
        check_loop_axes(grid, control, rate_given)
    if not rate_given:
        with pytest.raises(ParameterError, match=message):
            SweepSpec(base=preset(3), grid=grid, settings=Settings(control=control))


def test_delay_zero_axis_gives_the_rows_of_a_sweep_without_it():
    plain = small_spec('Kv=2:3:2', 'p=0.1:0.1:1', control='sampled', rate=250.0)
    digital = small_spec('Kv=2:3:2', 'delay=0:0:1', control='sampled', rate=250.0)
    rated = small_spec('Kv=2:3:2', 'rate=250:250:1', control='sampled', rate=1000.0)
    assert not plain.digital and digital.digital and rated.digital
    first = plain.columns.index('status')
    for index in range(2):
        expected = evaluate_point(plain, index)[first:]
        assert evaluate_point(digital, index)[first:] == expected
        assert evaluate_point(rated, index)[first:] == expected


def test_delay_axis_simulates_the_delayed_loop():
    spec = small_spec('rate=200:200:1', 'delay=0:10:2', control='sampled')
    rows = [dict(zip(spec.columns, evaluate_point(spec, index))) for index in range(2)]
    for row in rows:
        result = simulate(preset(3), 1.0, control='sampled', sample_rate=200.0,
                          output_rate=200.0, delay=int(row['delay']))
        assert row['V_end'] == float(result.V[-1])
    assert rows[1]['hold_share'] > 5.0 * rows[0]['hold_share']


def _decreasing_rows(axes, duration=2.0):
    spec = small_spec(*axes, duration=duration, control='sampled')
    summary = SummaryCollector(spec)
    rows = [row for batch in serial_batches(spec, 4) for row in batch.rows]
    for row in rows:
        summary.add(row)
    verdicts = [row[spec.columns.index('verdict')] for row in rows]
    return summary.to_json(status='complete', wall_time=1.0, cluster='test', files=[]), verdicts


def test_a_stiffer_wall_needs_a_faster_loop():
    # Case 3, delay 1 (a realtime loop's best), 2 s: the lowest rate at which V decreases is
    # 40 Hz at H = 1e3 and 50 Hz at H = 1e5 (hold share 0.21 and 0.22 there, 0.29 at 40 Hz).
    summary, verdicts = _decreasing_rows(['H=1e3:1e5:2', 'delay=1:1:1', 'rate=30:60:4'])
    boundary = {entry['H']: entry['lowest_rate'] for entry in summary['loop_boundaries']['rate']}
    assert boundary[1e5] > boundary[1e3] >= 40.0
    assert verdicts[0] == 'degraded' and verdicts[-1] == 'decrease'
    assert summary['loop_boundaries']['delay'] == [
        {'H': H, 'rate': rate, 'largest_delay': 1.0 if rate >= boundary[H] else None}
        for H in (1e3, 1e5) for rate in (30.0, 40.0, 50.0, 60.0)]
    lines = boundary_lines(summary)
    assert f'lowest rate where V decreases: {boundary[1e3]:g} at H = 1000, delay = 1' in lines


def test_largest_delay_ends_at_the_first_delay_that_does_not_decrease():
    summary, verdicts = _decreasing_rows(['rate=200:200:1', 'delay=0:15:4'])
    assert verdicts == ['decrease', 'decrease', 'degraded', 'degraded']
    assert summary['loop_boundaries'] == {
        'rate': [{'delay': float(delay), 'lowest_rate': None if delay >= 10 else 200.0}
                 for delay in (0, 5, 10, 15)],
        'delay': [{'rate': 200.0, 'largest_delay': 5.0}]}


def _record(path, run) -> None:
    """Write ``run`` as the recorder does (``bag.writer``): state, command, applied per tick."""
    recording = McapRecording(str(path))
    for key, topic in enumerate((STATE_TOPIC, COMMAND_TOPIC, APPLIED_TOPIC)):
        recording.add_topic(key, topic, TOPIC_TYPES[topic])
    recording.add_metadata(PARAMETERS_METADATA, parameters_metadata(
        run.scenario, run.rate, 'realtime', run.max_command_delay))
    states, commands, applied = state_payloads(run), command_payloads(run), applied_payloads(run)
    received = []
    for k, stamp in enumerate(run.stamp_ns.tolist()):
        wall = WALL_START_NS + stamp
        received += [(0, wall, states[k].tobytes()), (1, wall + 60_000, commands[k].tobytes())]
        if k < len(applied):
            received.append((2, wall + 70_000, applied[k].tobytes()))
    recording.write(received)
    recording.flush()
    recording.close()


@pytest.mark.parametrize('delay, verdict', [(2, 'decrease'), (10, 'degraded')])
def test_hold_share_and_verdict_agree_with_the_analysis_of_a_recorded_log(tmp_path, delay,
                                                                          verdict):
    # Case 3 at 200 Hz for 2 s: hold share 0.065 at d = 2, 0.37 at d = 10.
    spec = small_spec('rate=200:200:1', f'delay={delay}:{delay}:1', duration=2.0,
                      control='sampled')
    row = dict(zip(spec.columns, evaluate_point(spec, 0)))
    run = delayed_run(preset(3), 2.0, 200.0, delay, max_command_delay=1.0, wait_for_first=False)
    _record(tmp_path / 'loop.mcap', run)
    analysis = analyze(read_log(str(tmp_path / 'loop.mcap')))
    assert analysis.loop['command_delay_max_ticks'] == pytest.approx(delay, rel=1e-12)
    assert row['verdict'] == analysis.verdict == verdict
    np.testing.assert_allclose(row['hold_share'], analysis.loop['hold_share'], rtol=1e-9)
    np.testing.assert_allclose(row['hold_work'], analysis.loop['hold_work'], rtol=1e-9)
    assert (row['hold_share'] > DEGRADED_SHARE) == (verdict == 'degraded')


def test_continuous_control_has_no_hold_figures():
    row = dict(zip(small_spec('Kv=3:3:1', 'p=0.1:0.1:1').columns,
                   evaluate_point(small_spec('Kv=3:3:1', 'p=0.1:0.1:1'), 0)))
    assert row['hold_share'] is None and row['hold_work'] is None
