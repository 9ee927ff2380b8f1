"""
A launch_testing test of ``launch/impact_sim.launch.py``, the way ROS packages test launch files.

Run it with ``launch_test`` (the ROS 2 tools), the package on ``AMENT_PREFIX_PATH``::

    launch_test test/launch/test_impact_sim_launch.py mode:=realtime output:=/tmp/new.mcap

``test/test_ros2_launch.py`` does so in both modes; pytest collects this file itself only where
launch_testing's pytest plugin is installed (a ROS workspace, ``colcon test``). The launch file
runs with ``duration`` 1 s: the plant's "duration reached" line says the loop ran on the
controller's commands for 1 s of simulation. Then launch_testing shuts the launch down (SIGINT
to each node, as Ctrl-C does) and the post-shutdown tests check every exit code, that no node
printed a traceback or an error, and that the recorder finished its file.
"""

import os
import re
import unittest

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration
import launch_testing
import launch_testing.actions
import launch_testing.asserts

DURATION = 1.0
# Start-up of three nodes on a loaded 2-core machine, and 1 s of lockstep simulation.
WAIT_TIMEOUT = 60.0
BAD_LINE = re.compile(r'Traceback|\[ERROR\]|: error|Error:|exception', re.IGNORECASE)


# launch_testing finds the test by this function (no pytest marker: launch_test runs it
# without pytest).
def generate_test_description():
    launch_file = os.path.join(get_package_share_directory('impact_sim_ros'), 'launch',
                               'impact_sim.launch.py')
    return LaunchDescription([
        DeclareLaunchArgument('mode', default_value='lockstep'),
        DeclareLaunchArgument('output', description='the recording (MCAP; must not exist)'),
        IncludeLaunchDescription(
            PythonLaunchDescriptionSource(launch_file),
            launch_arguments={'mode': LaunchConfiguration('mode'),
                              'output': LaunchConfiguration('output'),
                              'duration': str(DURATION)}.items()),
        launch_testing.actions.ReadyToTest(),
    ])


class TestTheLoopRuns(unittest.TestCase):

    def test_every_node_is_ready(self, proc_output):
        proc_output.assertWaitFor('controller ready:', timeout=WAIT_TIMEOUT, stream='stderr')
        proc_output.assertWaitFor('plant ready: mode', timeout=WAIT_TIMEOUT, stream='stderr')
        proc_output.assertWaitFor('recorder]: ready after', timeout=WAIT_TIMEOUT,
                                  stream='stderr')

    def test_the_plant_reaches_the_duration(self, proc_output):
        proc_output.assertWaitFor(f'duration reached at t = {DURATION:.6f} s',
                                  timeout=WAIT_TIMEOUT, stream='stderr')


@launch_testing.post_shutdown_test()
class TestTheShutdown(unittest.TestCase):

    def test_every_node_exits_with_0(self, proc_info):
        launch_testing.asserts.assertExitCodes(proc_info)
        names = sorted(proc_info.process_names())
        self.assertEqual(len(names), 3, names)
        for name in ('recorder', 'plant', 'controller'):
            self.assertTrue(any(process.startswith(name) for process in names), names)

    def test_no_node_prints_a_traceback_or_an_error(self, proc_output):
        names = list(proc_output.process_names())
        self.assertEqual(len(names), 3, names)
        for name in names:
            text = ''.join(output.text.decode(errors='replace') for output in proc_output[name])
            bad = [line for line in text.splitlines() if BAD_LINE.search(line)]
            self.assertEqual(bad, [], name)

    def test_the_recorder_finishes_its_file(self, proc_output, test_args):
        output = test_args['output']
        launch_testing.asserts.assertInStderr(proc_output, f'wrote {output} and', 'recorder')
        self.assertTrue(os.path.isfile(output), output)
