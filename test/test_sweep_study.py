"""``sweeps.study.sweep`` called from Python: the result object, the files, and how it ends."""

import json
import os

from impact_sim_ros.errors import ClusterError, ParameterError
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.plotting.heatmap import write_heatmaps
from impact_sim_ros.sweeps import cluster as cluster_module
from impact_sim_ros.sweeps.grid import Axis, Grid
from impact_sim_ros.sweeps.points import Settings, SweepSpec
from impact_sim_ros.sweeps.runner import serial_batches
from impact_sim_ros.sweeps.study import sweep
from impact_sim_ros.sweeps.table import read_table, TableWriter
import pytest

AXES = ['Kv=0:6:3', 'p=-0.5:1:2']  # p = -0.5 is invalid: 3 of the 6 points
SETTINGS = Settings(duration=1.0)


@pytest.fixture(scope='module')
def complete(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp('study') / 'kv-p')
    finished = []
    result = sweep(preset(3), Grid.parse(AXES), folder=folder, settings=SETTINGS, workers=1,
                   metrics=['V_ratio'], held={'p': 1.0}, draw=write_heatmaps,
                   on_progress=finished.append)
    return result, finished


def test_the_result_names_what_was_done_and_written(complete):
    result, finished = complete
    assert result.status == 'complete' and result.error is None
    assert result.rows == 6 and sum(finished) == 6
    assert result.cluster == 'local cluster, 1 worker(s)'
    assert result.wall_time > 0.0 and result.startup_seconds > 0.0
    folder = result.folder
    assert result.table == os.path.join(folder, 'sweep.csv')
    assert result.summary_path == os.path.join(folder, 'summary.json')
    assert result.heatmaps == [os.path.join(folder, 'heatmap-V_ratio-Kv-p.png')]
    assert result.files == [result.table, *result.heatmaps, result.summary_path]
    assert sorted(os.listdir(folder)) == sorted(os.path.basename(path) for path in result.files)


def test_the_files_hold_what_the_result_says(complete, tmp_path):
    result, _ = complete
    with open(result.summary_path) as stream:
        assert json.load(stream) == result.summary
    assert result.summary['counts'] == {'points': 6, 'done': 6, 'ok': 3, 'invalid': 3,
                                        'failed': 0}
    assert result.summary['heatmap_slice'] == {'Kv': 0.0, 'p': 1.0}
    spec = SweepSpec(base=preset(3), grid=Grid.parse(AXES), settings=SETTINGS)
    assert result.spec == spec
    expected = tmp_path / 'expected.csv'
    with TableWriter(str(expected), spec.columns) as writer:
        for batch in serial_batches(spec):
            writer.write(batch.rows)
    with open(result.table, 'rb') as stream:
        assert stream.read() == expected.read_bytes()


def test_without_draw_there_are_no_heatmaps(tmp_path):
    grid = Grid((Axis('Kv', 0.0, 6.0, 2), Axis('p', 0.0, 1.0, 2)))
    result = sweep(preset(3), grid, folder=str(tmp_path / 'out'), settings=SETTINGS, workers=1)
    assert result.status == 'complete' and result.rows == 4
    assert result.heatmaps == [] and result.files == [result.table, result.summary_path]


def test_an_interrupt_keeps_the_rows_and_draws_nothing(tmp_path):
    def interrupt(points):
        raise KeyboardInterrupt

    def draw(collector, folder):
        raise AssertionError('heatmaps drawn for an interrupted study')

    result = sweep(preset(3), Grid.parse(AXES), folder=str(tmp_path / 'out'), settings=SETTINGS,
                   workers=1, batch_size=1, draw=draw, on_progress=interrupt)
    assert result.status == 'interrupted' and result.error is None
    assert result.rows < 6 and result.summary['counts']['done'] == result.rows
    _, rows = read_table(result.table)
    assert len(rows) == result.rows
    with open(result.summary_path) as stream:
        assert json.load(stream)['status'] == 'interrupted'


@pytest.mark.parametrize('options, message', [
    ({'held': {'p': 0.5}}, 'held: p = 0.5 is not on the axis; its values are -0.5, 1'),
    ({'metrics': ['V_ratio', 'bogus']}, 'unknown metric(s) bogus; valid: verdict'),
])
def test_bad_options_raise_before_anything_is_written(tmp_path, options, message):
    folder = tmp_path / 'out'
    with pytest.raises(ParameterError) as raised:
        sweep(preset(3), Grid.parse(AXES), folder=str(folder), workers=1, **options)
    assert message in str(raised.value)
    assert not folder.exists()


def test_a_folder_holding_a_sweep_is_refused(tmp_path):
    (tmp_path / 'sweep.csv').write_text('index\n')
    with pytest.raises(ParameterError, match='holds a sweep already'):
        sweep(preset(3), Grid.parse(AXES), folder=str(tmp_path), workers=1)


def test_an_unreachable_scheduler_raises_and_writes_nothing(monkeypatch, tmp_path):
    monkeypatch.setattr(cluster_module, 'CONNECT_TIMEOUT', 1.0)
    folder = tmp_path / 'out'
    with pytest.raises(ClusterError, match='cannot connect to the Dask scheduler'):
        sweep(preset(3), Grid.parse(AXES), folder=str(folder), scheduler='tcp://127.0.0.1:9')
    assert not (folder / 'sweep.csv').exists() and not (folder / 'summary.json').exists()
