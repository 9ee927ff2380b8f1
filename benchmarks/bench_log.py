"""
Log benchmark: analysing a recorded MCAP log of 1,000,000 states, and the bytes per state.

``run()`` returns figures named ``log.*`` (see ``run_all.py`` for the target):

- ``log.states``: states in the big log, a 20 s case-3 run in sampled control at 1 kHz
  (``simulate(..., control='sampled')``, the lockstep loop's trajectory) tiled ``TILES``
  times with increasing stamps, written by the test fixture's writer (``test/mcap_fixtures``)
  with the topics a real run has: /plant/state, /controller/command, /clock (every 10th tick),
  /diagnostics (1 Hz), in zstd chunks of about 1 s (``CHUNK_SIZE``) as the recorder writes
  them. Where the tiles join, x1 jumps back to -0.1 m: the analysis then finds ``TILES - 1``
  rises of V, which costs it nothing extra;
- ``log.analysis_states_per_s``: states per second of wall time for the whole
  ``read_log`` + ``analyze`` (median of ``REPEATS``), with ``log.read_log_s`` and
  ``log.analyze_s`` (the medians of the two parts);
- ``log.read_ros2_messages_states_per_s``: the same log's /plant/state messages decoded with
  ``mcap_ros2.reader.read_ros2_messages`` (topic filter, each message's stamp, positions,
  velocities and efforts taken into lists), once. If the first ``PROBE_MESSAGES`` messages
  predict more than ``ROS2_LIMIT`` s for the whole log, it stops there and the figure is named
  ``..._extrapolated_from_100k`` (linear extrapolation), as is the ratio;
- ``log.analysis_vs_read_ros2_messages``: the ratio of the two throughputs (target >= 10);
- ``log.bytes_per_state``: the big log's file size over its number of states (every topic);
  ``log.bytes_per_state_uncompressed``: the same for a ``SMALL_DURATION`` s log without
  compression; ``log.bytes_per_message.<topic>``: per message of one topic, from logs of that
  topic alone (zstd) minus a log of no topic.

The recorder's own loss at 1 kHz and 5 kHz is measured elsewhere (the recorder's benchmark).
"""

import gc
import os
import statistics
import sys
import tempfile
import time
from typing import Dict

from impact_sim_ros.analysis import analyze
from impact_sim_ros.bag.reader import read_log
from impact_sim_ros.contract import CLOCK_TOPIC, COMMAND_TOPIC, STATE_TOPIC
from impact_sim_ros.model.plant import tick_stamp_ns
from mcap.writer import CompressionType
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TEST_DIR = os.path.join(os.path.dirname(HERE), 'test')
CASE = 3
RATE = 1000.0
TILE_DURATION = 20.0
TILES = 50
REPEATS = 3
PROBE_MESSAGES = 100_000
ROS2_LIMIT = 60.0
SMALL_DURATION = 60.0
# Chunks of about 1 s of the 1 kHz loop (266 bytes of records per tick before compression), as
# the recorder writes them (its chunk_duration, 1 s by default), zstd-compressed.
CHUNK_SIZE = 266_000
TOPIC_FIGURES = {STATE_TOPIC: 'plant_state', COMMAND_TOPIC: 'controller_command',
                 CLOCK_TOPIC: 'clock'}


def fixtures():
    """Return the test helper module ``mcap_fixtures`` (the log writer of the tests)."""
    if TEST_DIR not in sys.path:
        sys.path.insert(0, TEST_DIR)
    import mcap_fixtures
    return mcap_fixtures


def tiled_run(tiles: int = TILES):
    """Return the case-3 run of ``TILE_DURATION`` s repeated ``tiles`` times, stamps rising."""
    base = fixtures().case_run(CASE, TILE_DURATION, RATE)
    count = len(base) * tiles
    stamps = np.array([tick_stamp_ns(k, RATE) for k in range(count)], dtype=np.int64)
    arrays = {name: np.tile(getattr(base, name), tiles)
              for name in ('x1', 'v1', 'x2', 'v2', 'fw', 'force')}
    return base.copy(stamp_ns=stamps, **arrays)


def head(run, count: int):
    """Return the first ``count`` ticks of ``run``."""
    names = ('stamp_ns', 'x1', 'v1', 'x2', 'v2', 'fw', 'force')
    return run.copy(**{name: getattr(run, name)[:count] for name in names})


def _analysis_times(path: str):
    read_times, analyze_times = [], []
    analysis = None
    for _ in range(REPEATS):
        gc.collect()
        start = time.perf_counter()
        log = read_log(path)
        middle = time.perf_counter()
        analysis = analyze(log)
        end = time.perf_counter()
        read_times.append(middle - start)
        analyze_times.append(end - middle)
        del log
    totals = [a + b for a, b in zip(read_times, analyze_times)]
    return (statistics.median(totals), statistics.median(read_times),
            statistics.median(analyze_times), analysis)


def _read_ros2_messages(path: str, total: int):
    """Decode the states with mcap_ros2; return (seconds, messages, extrapolated, x1)."""
    from mcap_ros2.reader import read_ros2_messages

    columns = ([], [], [], [], [], [], [])
    sec, nanosec, x1, x2, v1, v2, fw = columns
    gc.collect()
    start = time.perf_counter()
    messages = read_ros2_messages(path, topics=[STATE_TOPIC])
    count = 0
    extrapolated = False
    for item in messages:
        message = item.ros_msg
        sec.append(message.header.stamp.sec)
        nanosec.append(message.header.stamp.nanosec)
        x1.append(message.position[0])
        x2.append(message.position[1])
        v1.append(message.velocity[0])
        v2.append(message.velocity[1])
        fw.append(message.effort[1])
        count += 1
        if count == PROBE_MESSAGES and total > count:
            if (time.perf_counter() - start) * total / count > ROS2_LIMIT:
                extrapolated = True
                break
    elapsed = time.perf_counter() - start
    messages.close()
    return elapsed, count, extrapolated, np.array(x1)


def _size(run, **options):
    """Write ``run`` to a temporary log; return its size [bytes] and the messages per topic."""
    with tempfile.TemporaryDirectory(prefix='bench_log_') as folder:
        path = os.path.join(folder, 'log.mcap')
        counts = fixtures().write_log(path, run, **{'chunk_size': CHUNK_SIZE, **options})
        return os.path.getsize(path), counts


def run() -> Dict[str, float]:
    """Write the big log, time its analysis and mcap_ros2's decoding, size the logs."""
    figures: Dict[str, float] = {}
    start = time.perf_counter()
    big = tiled_run()
    states = len(big)
    figures['log.states'] = states
    with tempfile.TemporaryDirectory(prefix='bench_log_') as folder:
        path = os.path.join(folder, 'tiled.mcap')
        counts = fixtures().write_log(path, big, chunk_size=CHUNK_SIZE)
        figures['log.write_s'] = time.perf_counter() - start
        size = os.path.getsize(path)
        figures['log.bytes_per_state'] = size / states
        figures['log.file_mb'] = size / 1e6

        total, read_s, analyze_s, analysis = _analysis_times(path)
        if len(analysis.t) != states:
            raise RuntimeError(f'the analysis saw {len(analysis.t)} states, wrote {states}')
        figures['log.analysis_states_per_s'] = states / total
        figures['log.read_log_s'] = read_s
        figures['log.analyze_s'] = analyze_s

        seconds, decoded, extrapolated, x1 = _read_ros2_messages(path, counts[STATE_TOPIC])
        if not np.array_equal(x1, big.x1[:decoded]):
            raise RuntimeError('mcap_ros2 decoded other x1 values than were written')
        suffix = f'_extrapolated_from_{PROBE_MESSAGES // 1000}k' if extrapolated else ''
        ros2_rate = decoded / seconds
        figures[f'log.read_ros2_messages_states_per_s{suffix}'] = ros2_rate
        figures[f'log.read_ros2_messages_s{suffix}'] = states / ros2_rate
        figures[f'log.analysis_vs_read_ros2_messages{suffix}'] = (
            figures['log.analysis_states_per_s'] / ros2_rate)
        del analysis, x1
    del big

    small = head(tiled_run(int(SMALL_DURATION // TILE_DURATION)), int(SMALL_DURATION * RATE) + 1)
    size, _ = _size(small, compression=CompressionType.NONE)
    figures['log.bytes_per_state_uncompressed'] = size / len(small)
    empty, _ = _size(small, topics=[])
    for topic, name in TOPIC_FIGURES.items():
        size, counts = _size(small, topics=[topic])
        figures[f'log.bytes_per_message.{name}'] = (size - empty) / counts[topic]
    return figures


if __name__ == '__main__':
    for key, value in sorted(run().items()):
        print(f'{key} = {value:.6g}')
