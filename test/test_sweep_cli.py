"""``impact-sim sweep`` end to end on local Dask clusters, and its argument errors."""

import contextlib
import csv
import io
import json
import os
import re

from impact_sim_ros.cli.main import main
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.sweeps.grid import apply
from impact_sim_ros.sweeps.metrics import HEATMAP_METRICS
from impact_sim_ros.sweeps.study import heatmap_metrics
from impact_sim_ros.sweeps.table import read_table
from PIL import Image
import pytest

GRID = ['--case', '3', '--grid', 'Kv=0:6:4', '--grid', 'p=-0.5:1:4', '--duration', '2']
# Of continuous control: every heatmap metric but the hold's, which only sampled control has.
CONTINUOUS_HEATMAPS = heatmap_metrics(None, 'continuous')
ERROR_PREFIX = 'impact-sim sweep: error: '


def run_cli(argv):
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(argv)
    return code, stdout.getvalue(), stderr.getvalue()


@pytest.fixture(scope='module')
def sweeps(tmp_path_factory):
    """Sweep the Kv x p grid (4 x 4, one row of invalid p) with 1 and with 2 workers."""
    results = {}
    for workers in (1, 2):
        folder = str(tmp_path_factory.mktemp('sweep') / f'workers{workers}')
        code, out, err = run_cli(['sweep', *GRID, '--workers', str(workers), '--out', folder,
                                  '--no-progress'])
        assert code == 0, err
        results[workers] = (folder, out, err)
    return results


def test_same_table_with_one_and_two_workers(sweeps):
    tables = []
    for workers in (1, 2):
        with open(os.path.join(sweeps[workers][0], 'sweep.csv'), 'rb') as stream:
            tables.append(stream.read())
    assert tables[0] == tables[1]
    header, rows = read_table(os.path.join(sweeps[1][0], 'sweep.csv'))
    assert header[:5] == ['index', 'Kv', 'p', 'status', 'error']
    assert [int(row['index']) for row in rows] == list(range(16))
    assert [(float(row['Kv']), float(row['p'])) for row in rows[:5]] == [
        (0.0, -0.5), (0.0, 0.0), (0.0, 0.5), (0.0, 1.0), (2.0, -0.5)]


def test_invalid_points_are_recorded_with_their_error(sweeps):
    _, rows = read_table(os.path.join(sweeps[2][0], 'sweep.csv'))
    invalid = [row for row in rows if float(row['p']) < 0.0]
    assert len(invalid) == 4
    for row in invalid:
        assert row['status'] == 'invalid' and row['error'] == 'p = -0.5 must be >= 0'
        assert row['verdict'] == '' and row['V_ratio'] == ''
    valid = [row for row in rows if float(row['p']) >= 0.0]
    assert {row['status'] for row in valid} == {'ok'}
    assert {row['verdict'] for row in valid} == {'decrease'}


def test_known_point_matches_simulate(sweeps, tmp_path):
    _, rows = read_table(os.path.join(sweeps[1][0], 'sweep.csv'))
    row = rows[14]  # Kv = 6, p = 0.5
    assert (float(row['Kv']), float(row['p'])) == (6.0, 0.5)
    params = tmp_path / 'point.yaml'
    params.write_text(apply(preset(3), {'Kv': 6.0, 'p': 0.5}).to_yaml())
    trajectory = tmp_path / 'point.csv'
    code, out, err = run_cli(['simulate', '--params-file', str(params), '--duration', '2',
                              '--out', str(trajectory)])
    assert code == 0, err
    with open(trajectory, newline='') as stream:
        samples = list(csv.DictReader(stream))
    assert float(row['V0']) == float(samples[0]['V'])
    assert float(row['V_end']) == float(samples[-1]['V'])
    assert float(row['peak_force']) == max(float(sample['fw']) for sample in samples)
    impacts = int(re.search(r'(\d+) impact\(s\)', out).group(1))
    assert int(row['impacts']) == impacts
    ratio = float(re.search(r'V\(end\)/V\(0\):\s+(\S+)', out).group(1))
    assert float(row['V_ratio']) == pytest.approx(ratio, rel=1e-5)


def test_heatmaps_have_the_grid_shape(sweeps):
    folder = sweeps[2][0]
    assert set(HEATMAP_METRICS) - set(CONTINUOUS_HEATMAPS) == {'hold_share'}
    for name in CONTINUOUS_HEATMAPS:
        path = os.path.join(folder, f'heatmap-{name}-Kv-p.png')
        with Image.open(path) as image:
            assert image.format == 'PNG'
            assert image.text['shape'] == '4x4'  # p (y) x Kv (x)
            assert image.text['x axis'].startswith('Kv=')


def test_summary_and_report(sweeps):
    for workers in (1, 2):
        folder, out, err = sweeps[workers]
        assert err == ''
        with open(os.path.join(folder, 'summary.json')) as stream:
            summary = json.load(stream)
        assert summary['status'] == 'complete' and summary['error'] is None
        assert summary['counts'] == {'points': 16, 'done': 16, 'ok': 12, 'invalid': 4,
                                     'failed': 0}
        assert summary['verdicts'] == {'decrease': 12}
        assert summary['cluster'] == f'local cluster, {workers} worker(s)'
        assert [axis['name'] for axis in summary['grid']] == ['Kv', 'p']
        assert summary['settings'] == {'duration': 2.0, 'control': 'continuous', 'rate': 1000.0}
        assert summary['best']['V_ratio']['parameters'] == {'Kv': 6.0, 'p': 1.0}
        assert all(os.path.exists(path) for path in summary['files'])
        assert len(summary['files']) == 2 + len(CONTINUOUS_HEATMAPS)
        assert summary['wall_time'] > 0.0
        assert 'points:         16 done: 12 ok, 4 invalid, 0 failed' in out
        assert f'wrote:          {os.path.join(folder, "sweep.csv")}' in out


@pytest.mark.parametrize('argv, message', [
    (['--case', '3', '--grid', 'Kv=0:1:2'], '--grid: a sweep needs at least 2 axes'),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'Kv=0:1:3'],
     '--grid: parameter(s) Kv given as more than one axis'),
    (['--case', '3', '--grid', 'Kx=0:1:2', '--grid', 'p=0:1:2'],
     "argument --grid: Kx=0:1:2: unknown parameter 'Kx'; valid: m1, k1, c1, m2, k2, c2, H, p, "
     'Kp, Kv, Kf, xd, x1_0, v1_0, x2_0, v2_0'),
    (['--case', '3', '--grid', 'Kv=0:1:0', '--grid', 'p=0:1:2'],
     'argument --grid: Kv=0:1:0: COUNT 0 must be an integer >= 1'),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--slice', 'H=1'],
     "--slice: 'H' is no axis of the grid (axes: Kv, p)"),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--slice', 'p=0.5'],
     '--slice: p = 0.5 is not on the axis; its values are 0, 1'),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--slice', 'p'],
     "argument --slice: 'p': expected NAME=VALUE"),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--metrics', 'V_ratio,bogus'],
     "argument --metrics: 'V_ratio,bogus': unknown metric(s) bogus; valid: verdict"),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--workers', '0'],
     "argument --workers: must be an integer >= 1, got '0'"),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--workers', '2',
      '--scheduler', 'tcp://127.0.0.1:8786'],
     'argument --scheduler: not allowed with argument --workers'),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2', '--duration', '0'],
     "argument --duration: must be a finite number > 0 [s], got '0'"),
    (['--grid', 'Kv=0:1:2', '--grid', 'p=0:1:2'],
     'one of the arguments --case --params-file is required'),
    (['--case', '3', '--grid', 'rate=100:200:2', '--grid', 'H=1e3:1e4:2'],
     '--grid: rate axis: the rate of the digital loop needs sampled control (--control '
     'sampled), not continuous'),
    (['--case', '3', '--grid', 'Kv=0:1:2', '--grid', 'delay=0:2:3'],
     '--grid: delay axis: the delay of the digital loop needs sampled control'),
    (['--case', '3', '--control', 'sampled', '--grid', 'Kv=0:1:2', '--grid', 'delay=0:3:3'],
     '--grid: delay axis: delay = 1.5 must be a whole number of ticks >= 0'),
    (['--case', '3', '--control', 'sampled', '--grid', 'Kv=0:1:2', '--grid', 'delay=-1:1:3'],
     '--grid: delay axis: delay = -1.0 must be a whole number of ticks >= 0'),
    (['--case', '3', '--control', 'sampled', '--grid', 'rate=-100:100:3', '--grid',
      'Kv=0:1:2'], '--grid: rate axis: rate = -100.0 Hz must be > 0'),
    (['--case', '3', '--control', 'sampled', '--rate', '500', '--grid', 'rate=100:200:2',
      '--grid', 'Kv=0:1:2'],
     '--grid: rate axis: give the controller rate either as an axis or as --rate, not both'),
])
def test_argument_errors_are_one_line(argv, message, tmp_path):
    code, out, err = run_cli(['sweep', *argv, '--out', str(tmp_path / 'out')])
    assert code == 2
    assert out == ''
    assert len(err.splitlines()) == 1, err
    assert err.startswith(ERROR_PREFIX) and message in err, err
    assert not os.path.exists(tmp_path / 'out' / 'sweep.csv')


def test_rate_and_delay_axes_end_to_end(tmp_path):
    folder = str(tmp_path / 'loop')
    code, out, err = run_cli(['sweep', '--case', '3', '--control', 'sampled', '--grid',
                              'rate=30:50:2', '--grid', 'delay=0:1:2', '--duration', '2',
                              '--workers', '1', '--metrics', 'hold_share', '--out', folder,
                              '--no-progress'])
    assert code == 0, err
    _, rows = read_table(os.path.join(folder, 'sweep.csv'))
    verdicts = {(float(row['rate']), float(row['delay'])): row['verdict'] for row in rows}
    # Case 3 for 2 s: at delay 1 the hold undoes the damping at 30 Hz, not at 50 Hz.
    assert verdicts == {(30.0, 0.0): 'decrease', (30.0, 1.0): 'degraded',
                        (50.0, 0.0): 'decrease', (50.0, 1.0): 'decrease'}
    assert all(float(row['hold_share']) > 0.0 for row in rows)
    with open(os.path.join(folder, 'summary.json')) as stream:
        summary = json.load(stream)
    assert summary['settings']['rate'] is None
    assert summary['loop_boundaries']['rate'] == [
        {'delay': 0.0, 'lowest_rate': 30.0}, {'delay': 1.0, 'lowest_rate': 50.0}]
    assert summary['loop_boundaries']['delay'] == [
        {'rate': 30.0, 'largest_delay': 0.0}, {'rate': 50.0, 'largest_delay': 1.0}]
    assert "sampled (each point's rate) control" in out
    assert 'largest delay where V decreases: 0 at rate = 30' in out
    assert os.path.exists(os.path.join(folder, 'heatmap-hold_share-rate-delay.png'))


def test_out_folder_holding_a_sweep_is_refused(tmp_path):
    folder = tmp_path / 'used'
    folder.mkdir()
    (folder / 'summary.json').write_text('{}')
    code, _, err = run_cli(['sweep', *GRID, '--out', str(folder)])
    assert code == 2
    assert f'--out {folder}: holds a sweep already (summary.json); choose a new folder' in err


def test_missing_params_file_is_one_line(tmp_path):
    code, _, err = run_cli(['sweep', '--params-file', str(tmp_path / 'none.yaml'), '--grid',
                            'Kv=0:1:2', '--grid', 'p=0:1:2', '--out', str(tmp_path / 'out')])
    assert code == 2 and 'none.yaml: cannot read' in err and len(err.splitlines()) == 1
