"""
The stop loop of test/test_ros2_launch.py at full length: 20 launches and stops per mode.

Usage, with the ROS 2 command-line tools on PATH::

    source "${TMPDIR:-/tmp}/ros2-tools/env.sh"
    .venv/bin/python benchmarks/launch_stops.py [--rounds 20]

Each round starts ``ros2 launch impact_sim_ros impact_sim.launch.py`` and stops it at a random
moment (seeded): Ctrl-C to the process group and SIGINT to launch alone, in turn. The test runs
under pytest (its DDS isolation, its checks); this prints each mode's count of failed stops and
exits with pytest's code. Some 5-10 s a round on 2 cores: too long for the default suite, which
runs 2 rounds per mode.
"""

import argparse
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TEST = 'test/test_ros2_launch.py::test_launch_stops_cleanly_at_any_moment'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--rounds', type=int, default=20, help='rounds per mode (20)')
    args = parser.parse_args()
    env = dict(os.environ, LAUNCH_STOP_ROUNDS=str(args.rounds))
    prefixes = [sys.prefix] + [entry for entry in env.get('AMENT_PREFIX_PATH', '').split(
        os.pathsep) if entry and entry != sys.prefix]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    result = subprocess.run([sys.executable, '-m', 'pytest', TEST, '-q', '-s', '-rfEs'],
                            cwd=ROOT, env=env, capture_output=True, text=True)
    counts = [line for line in result.stdout.splitlines() if 'failed stops of' in line]
    print('\n'.join(counts) if counts else result.stdout[-4000:])
    if result.returncode != 0:
        print(result.stdout[-20000:], result.stderr[-4000:], sep='\n', file=sys.stderr)
    return result.returncode


if __name__ == '__main__':
    sys.exit(main())
