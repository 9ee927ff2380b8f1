"""
Clean shutdown, always: SIGINT and SIGTERM end every node with exit 0, no traceback, no error.

Each round starts the recorder, the plant and the controller of a running loop and stops them
all with one signal at a random moment (importing, building the node, or with the loop threads
publishing, waiting or integrating right then), alternating SIGINT and SIGTERM. ``ROUNDS``
rounds per mode; the number of failed stops must be 0. The moments are drawn from a seeded
generator, so a failure can be replayed.

A node may get more than one signal: Ctrl-C under ``ros2 launch`` is SIGINT from the terminal
to the whole process group and, a moment later, the SIGINT launch forwards to each node; a
supervisor may follow with SIGTERM. The burst test signals every node again and again until it
has exited, which hits each moment of its shutdown, the interpreter's finalization as well.
"""

import random
import re
import signal
import time

import pytest
from ros_helpers import config_file

ROUNDS = 20
# The loop runs from about 0.5 s after the start; stops before that hit the start-up. The
# first 0.1 s or so are the interpreter's own start and the ROS wheels' re-exec of it (a .pth
# file), before any code of the package runs: a signal there has its default effect.
STOP_AFTER = (0.2, 1.5)
STOP_TIMEOUT = 10.0
START_TIMEOUT = 60.0
BURST_PERIOD = 0.005
BAD_LINE = re.compile(r'Traceback|\[ERROR\]|: error|Error:|exception', re.IGNORECASE)


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_every_node_stops_cleanly_on_a_signal_at_any_moment(ros, tmp_path, mode):
    draw = random.Random(f'shutdown-{mode}')
    failures = []
    for round_ in range(ROUNDS):
        sig = signal.SIGINT if round_ % 2 == 0 else signal.SIGTERM
        output = tmp_path / f'recording-{round_}.mcap'
        processes = [
            ros.start('recorder', ['--ros-args', '-p', f'output:={output}']),
            ros.start('plant', ['--ros-args', '--params-file', config_file(3),
                                '-p', f'mode:={mode}']),
            ros.start('controller', ['--ros-args', '--params-file', config_file(3)]),
        ]
        time.sleep(draw.uniform(*STOP_AFTER))
        for process in processes:
            process.expected_running = False
            process.process.send_signal(sig)
        for process in processes:
            try:
                code = process.process.wait(STOP_TIMEOUT)
            except Exception:  # noqa: B902 - a node that does not stop is a failure too
                process.process.kill()
                code = 'did not stop'
            bad = [line for line in process.log(last=10 ** 6).splitlines()
                   if BAD_LINE.search(line)]
            if code != 0 or bad:
                failures.append(f'round {round_} ({sig.name}): {process.name} exit {code}:\n'
                                + process.log(last=3000))
        ros.processes.clear()
    assert not failures, f'{len(failures)} failed stops of {3 * ROUNDS}:\n' + '\n'.join(failures)


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_every_node_exits_0_when_signalled_again_and_again_while_it_stops(ros, tmp_path, mode):
    output = tmp_path / 'recording.mcap'
    processes = [
        ros.start('recorder', ['--ros-args', '-p', f'output:={output}']),
        ros.start('plant', ['--ros-args', '--params-file', config_file(3),
                            '-p', f'mode:={mode}']),
        ros.start('controller', ['--ros-args', '--params-file', config_file(3)]),
    ]
    ros.wait_until(lambda: all(ready in process.log(last=10 ** 6) for process, ready in zip(
        processes, ('ready after', 'plant ready', 'controller ready'))), START_TIMEOUT,
        'every node ready')
    deadline = time.monotonic() + STOP_TIMEOUT
    sent = 0
    while any(process.alive() for process in processes) and time.monotonic() < deadline:
        for process in processes:
            process.expected_running = False
            if process.alive():
                process.process.send_signal((signal.SIGINT, signal.SIGTERM)[sent % 2])
        sent += 1
        time.sleep(BURST_PERIOD)
    codes = {process.name: process.stop() for process in processes}
    assert codes == {'recorder-0': 0, 'plant-1': 0, 'controller-2': 0}, ros.logs()
    for process in processes:
        bad = [line for line in process.log(last=10 ** 6).splitlines() if BAD_LINE.search(line)]
        assert bad == [], process.describe()
    assert sent > 2
