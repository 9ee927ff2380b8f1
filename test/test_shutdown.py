"""
Clean shutdown, always: SIGINT and SIGTERM end every node with exit 0, no traceback, no error.

Each round starts the recorder, the plant and the controller of a running loop and stops them
all with one signal at a random moment (importing, building the node, or with the loop threads
publishing, waiting or integrating right then), alternating SIGINT and SIGTERM. ``ROUNDS``
rounds per mode; the number of failed stops must be 0. The moments are drawn from a seeded
generator, so a failure can be replayed.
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


def test_signals_repeated_until_the_end_still_exit_0(ros, tmp_path):
    """
    An impatient Ctrl-C: SIGINT after SIGINT until each node is gone, still exit 0.

    A signal that came during the interpreter's last teardown, once the node had finished,
    once killed it by its default action (exit -2, which ``ros2 run`` prints as "Interrupt").
    """
    processes = [
        ros.start('recorder', ['--ros-args', '-p', f'output:={tmp_path / "recording.mcap"}']),
        ros.start('plant', ['--ros-args', '--params-file', config_file(3),
                            '-p', 'mode:=lockstep']),
        ros.start('controller', ['--ros-args', '--params-file', config_file(3)]),
    ]
    ros.wait_until(lambda: all('ready' in process.log() for process in processes), 30.0,
                   'every node ready')
    for process in processes:
        process.expected_running = False
    deadline = time.monotonic() + STOP_TIMEOUT
    while any(process.alive() for process in processes) and time.monotonic() < deadline:
        for process in processes:
            if process.alive():
                process.process.send_signal(signal.SIGINT)
        time.sleep(0.005)
    codes = {process.name: process.stop() for process in processes}
    assert codes == {process.name: 0 for process in processes}, ros.logs()
    for process in processes:
        assert not BAD_LINE.search(process.log(last=10 ** 6)), process.describe()
