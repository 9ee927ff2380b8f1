"""
Launch the plant and the controller of impact_sim_ros (ROS 2 Jazzy).

    ros2 launch impact_sim_ros impact_sim.launch.py
    ros2 launch impact_sim_ros impact_sim.launch.py mode:=realtime duration:=10.0
    ros2 launch impact_sim_ros impact_sim.launch.py params_file:=/path/to/case5.yaml

The plant publishes /clock; the controller runs on that simulation time (use_sim_time), the
plant on the wall clock. Unlike ``impact-sim run`` this starts the plant at once (not paused):
in lockstep it waits by itself for ``min_subscribers`` state subscribers (the controller) and a
command publisher; in realtime it ticks from the start. Stop it with Ctrl-C.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = 'impact_sim_ros'


def generate_launch_description():
    """Return the launch description: the arguments, the plant and the controller nodes."""
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config', 'case3.yaml')
    params_file = LaunchConfiguration('params_file')
    mode = LaunchConfiguration('mode')
    rate_hz = LaunchConfiguration('rate_hz')
    duration = LaunchConfiguration('duration')
    arguments = [
        DeclareLaunchArgument(
            'params_file', default_value=default_params,
            description='ROS 2 parameter file with the sections plant and controller'),
        DeclareLaunchArgument(
            'mode', default_value='lockstep', choices=['lockstep', 'realtime'],
            description='plant loop: lockstep (deterministic) or realtime (wall clock)'),
        DeclareLaunchArgument(
            'rate_hz', default_value='1000.0', description='plant tick rate [Hz]'),
        DeclareLaunchArgument(
            'duration', default_value='0.0',
            description='simulation time after which the plant stops [s] (0: never)'),
    ]
    # The file first, then the launch arguments: a later definition of a parameter wins.
    plant = Node(
        package=PACKAGE, executable='plant', name='plant', output='screen',
        parameters=[params_file, {
            'mode': ParameterValue(mode, value_type=str),
            'rate_hz': ParameterValue(rate_hz, value_type=float),
            'duration': ParameterValue(duration, value_type=float),
        }])
    controller = Node(
        package=PACKAGE, executable='controller', name='controller', output='screen',
        parameters=[params_file, {'use_sim_time': True}])
    # The recorder (next issue) goes here, conditional on a launch argument, e.g.
    #   DeclareLaunchArgument('record', default_value='true'), and
    #   Node(package=PACKAGE, executable='recorder', name='recorder', output='screen',
    #        parameters=[params_file, {'use_sim_time': True}],
    #        condition=IfCondition(LaunchConfiguration('record')))
    # with `from launch.conditions import IfCondition`. Listed before the plant, it is up
    # first; raise the plant's min_subscribers by one so that lockstep waits for it too.
    return LaunchDescription([*arguments, plant, controller])
