"""
The sweep on Dask: a dead worker, a failing batch, an existing cluster, and Ctrl-C.

The module's cluster runs with ``allowed-failures`` 0, so that the first worker death makes the
scheduler give up on the batch (``KilledWorker``) and the sweep's own resubmission is what
brings it back; with Dask's default the scheduler would reschedule it on its own first.
"""

import contextlib
import io
import json
import logging
import os
import signal
import subprocess
import sys
import time

import dask
from distributed import Client, LocalCluster
from impact_sim_ros.cli.main import main
from impact_sim_ros.errors import SweepError
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.sweeps import cluster as cluster_module
from impact_sim_ros.sweeps.grid import Grid, parse_axis
from impact_sim_ros.sweeps.points import evaluate_batch, Settings, SweepSpec
from impact_sim_ros.sweeps.runner import BatchRunner, serial_batches
from impact_sim_ros.sweeps.table import read_table, TableWriter
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRID = ['--case', '3', '--grid', 'Kv=0:6:3', '--grid', 'p=0:1:2', '--duration', '1']


def spec_of(duration=1.0):
    grid = Grid((parse_axis('Kv=0:6:3'), parse_axis('p=0:1:2')))
    return SweepSpec(base=preset(3), grid=grid, settings=Settings(duration=duration))


def expected_rows(spec):
    return [row for batch in serial_batches(spec) for row in batch.rows]


@pytest.fixture(scope='module')
def cluster():
    with dask.config.set({'distributed.scheduler.allowed-failures': 0}):
        local = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                             host='127.0.0.1', dashboard_address=None,
                             scheduler_kwargs={'dashboard_address': '127.0.0.1:0'},
                             silence_logs=logging.CRITICAL)
    try:
        yield local
    finally:
        local.close()


@pytest.fixture
def client(cluster):
    with Client(cluster, set_as_default=False) as connected:
        # A worker killed by an earlier test is restarted by its nanny: wait for it.
        connected.wait_for_workers(2, timeout=60)
        yield connected


def test_dead_worker_loses_only_its_batch(client, tmp_path):
    spec = spec_of()
    marker = str(tmp_path / 'crashed')

    def crash_once(spec, start, stop):
        # The worker running points 2..3 dies the first time, as a crashed process would.
        if start == 2 and not os.path.exists(marker):
            with open(marker, 'w'):
                pass
            os._exit(1)
        return evaluate_batch(spec, start, stop)

    runner = BatchRunner(client, spec, threads=2, batch_size=2, function=crash_once)
    rows = [row for batch in runner.batches() for row in batch.rows]
    assert os.path.exists(marker)
    assert rows == expected_rows(spec)
    assert runner.retries == 1 and runner.submitted == 4


def test_a_failing_batch_stops_the_sweep(client):
    def broken(spec, start, stop):
        raise ImportError('no module named impact_sim_ros')

    runner = BatchRunner(client, spec_of(), threads=2, function=broken)
    # Two one-point batches are in flight first: either may be the one reported.
    with pytest.raises(SweepError, match=r'^batch of points ([01])\.\.\1 failed: ImportError: '
                                         'no module named impact_sim_ros$'):
        list(runner.batches())
    assert runner.retries == 0


def test_scheduler_option_runs_on_the_cluster_and_leaves_it(cluster, client, tmp_path):
    folder = tmp_path / 'remote'
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(['sweep', *GRID, '--scheduler', cluster.scheduler_address, '--out',
                     str(folder), '--metrics', 'none', '--no-progress'])
    assert code == 0, stderr.getvalue()
    summary = json.loads((folder / 'summary.json').read_text())
    assert summary['cluster'] == f'scheduler {cluster.scheduler_address}, 2 thread(s)'
    expected = tmp_path / 'expected.csv'
    spec = spec_of()
    with TableWriter(str(expected), spec.columns) as writer:
        writer.write(expected_rows(spec))
    assert (folder / 'sweep.csv').read_bytes() == expected.read_bytes()
    assert sorted(os.listdir(folder)) == ['summary.json', 'sweep.csv']
    # Not closed: the cluster still has its workers and runs tasks.
    assert len(cluster.scheduler_info['workers']) == 2
    assert client.submit(sum, [1, 2]).result(timeout=30) == 3


def test_unreachable_scheduler_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(cluster_module, 'CONNECT_TIMEOUT', 1.0)
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(['sweep', *GRID, '--scheduler', 'tcp://127.0.0.1:9', '--out',
                     str(tmp_path / 'out')])
    err = stderr.getvalue()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith('impact-sim sweep: error: --scheduler tcp://127.0.0.1:9: cannot '
                          'connect to the Dask scheduler tcp://127.0.0.1:9: ')
    assert not (tmp_path / 'out' / 'sweep.csv').exists()


def _rows(path) -> int:
    try:
        with open(path, encoding='utf-8') as stream:
            return max(sum(1 for _ in stream) - 1, 0)
    except FileNotFoundError:
        return 0


def _group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


def test_ctrl_c_stops_cleanly_and_keeps_the_rows(tmp_path):
    folder = tmp_path / 'interrupted'
    table = folder / 'sweep.csv'
    command = [sys.executable, '-m', 'impact_sim_ros.cli.main', 'sweep', '--case', '3',
               '--grid', 'Kv=0:6:20', '--grid', 'p=0:1:20', '--duration', '5', '--workers',
               '1', '--batch-size', '2', '--out', str(folder)]
    process = subprocess.Popen(command, cwd=ROOT, stdin=subprocess.DEVNULL,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    group = process.pid
    try:
        deadline = time.monotonic() + 120.0
        while _rows(table) < 4:
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, 'no rows written in 120 s'
            time.sleep(0.05)
        # A terminal's Ctrl-C signals the whole foreground process group, workers included.
        os.killpg(group, signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(group, signal.SIGKILL)
            process.wait()
    assert process.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith('impact-sim sweep: interrupted: ')
    header, rows = read_table(str(table))
    assert 4 <= len(rows) < 400
    assert [int(row['index']) for row in rows] == list(range(len(rows)))
    assert all(len(row) == len(header) and row['status'] == 'ok' for row in rows)
    assert f'{len(rows)} of 400 points written to {table}' in lines[0]
    summary = json.loads((folder / 'summary.json').read_text())
    assert summary['status'] == 'interrupted'
    assert summary['counts']['done'] == len(rows)
    assert not any(name.startswith('heatmap-') for name in os.listdir(folder))
    # Every process of the sweep (the cluster's workers too) has ended.
    deadline = time.monotonic() + 30.0
    while _group_alive(group):
        assert time.monotonic() < deadline, 'processes of the sweep still running'
        time.sleep(0.05)
