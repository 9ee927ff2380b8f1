"""
Launch the recorder, the plant and the controller of impact_sim_ros (ROS 2 Jazzy).

    ros2 launch impact_sim_ros impact_sim.launch.py
    ros2 launch impact_sim_ros impact_sim.launch.py mode:=realtime duration:=10.0
    ros2 launch impact_sim_ros impact_sim.launch.py delay_ticks:=3
    ros2 launch impact_sim_ros impact_sim.launch.py params_file:=/path/to/case5.yaml
    ros2 launch impact_sim_ros impact_sim.launch.py output:=runs/a/recording.mcap
    ros2 launch impact_sim_ros impact_sim.launch.py record:=false
    ros2 launch impact_sim_ros impact_sim.launch.py view:=true

The plant publishes /clock. Every node runs on the wall clock: a /clock subscription at the
loop rate would cost the controller as much as the states, and the recorder would deserialize
/clock as well; the commands carry the stamps of the states they answer. The recorder
(``record``, default true) writes every message of the loop to ``output`` (an existing file is
never overwritten: give a new name each time). Unlike ``impact-sim run`` this starts the plant
at once (not paused): it waits by itself for ``min_subscribers`` state subscribers (the
controller, and the recorder when recording) and, in realtime, for the controller's answer to
the first state, in lockstep for a command publisher. The recorder's
start parameters come from the plant's and the controller's parameter services as soon as they
answer. Stop it with Ctrl-C: the recorder, stopped with the others, first takes what it has
received and then finishes its file. (SIGINT to ``ros2 launch`` alone does the same; SIGTERM
does not: launch then dies at once and leaves the nodes running, ros2/launch#666.)

``delay_ticks`` (lockstep) is the plant's loop delay d: the force held over tick k is the command
answering the state of tick k - d (f = 0 while k < d); the controller then answers every state
(``answer_every_state``), as the plant, d states ahead, needs.

``view:=true`` also starts the scene node (``/plant/markers``, ``/plant/energy`` for RViz or
Foxglove; it takes the plant's and the controller's parameters from the nodes; in realtime its
threads run with SCHED_IDLE, taking only CPU the loop leaves). The recorder
here records the loop's topics only: ``impact-sim run --scene`` records the scene's too.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = 'impact_sim_ros'


def generate_launch_description():
    """Return the launch description: the arguments, the recorder, plant, controller, scene."""
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config', 'case3.yaml')
    params_file = LaunchConfiguration('params_file')
    mode = LaunchConfiguration('mode')
    rate_hz = LaunchConfiguration('rate_hz')
    duration = LaunchConfiguration('duration')
    delay_ticks = LaunchConfiguration('delay_ticks')
    record = LaunchConfiguration('record')
    output = LaunchConfiguration('output')
    view = LaunchConfiguration('view')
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
        DeclareLaunchArgument(
            'delay_ticks', default_value='0',
            description='lockstep: the loop delay d [ticks], the force held over tick k the '
                        'answer to the state of tick k - d (0: plain lockstep)'),
        DeclareLaunchArgument(
            'record', default_value='true', choices=['true', 'false'],
            description='record the loop with the recorder node'),
        DeclareLaunchArgument(
            'output', default_value='recording.mcap',
            description='the recording (MCAP; must not exist), relative to the working '
                        'directory'),
        DeclareLaunchArgument(
            'view', default_value='false', choices=['true', 'false'],
            description='start the scene node: /plant/markers and /plant/energy for RViz or '
                        'Foxglove'),
    ]
    # The controller, plus the recorder when recording.
    min_subscribers = PythonExpression(['2 if "', record, '" == "true" else 1'])
    # Listed before the plant, the recorder is up first.
    recorder = Node(
        package=PACKAGE, executable='recorder', name='recorder', output='screen',
        parameters=[{'output': ParameterValue(output, value_type=str)}],
        condition=IfCondition(record))
    # The file first, then the launch arguments: a later definition of a parameter wins.
    plant = Node(
        package=PACKAGE, executable='plant', name='plant', output='screen',
        parameters=[params_file, {
            'mode': ParameterValue(mode, value_type=str),
            'rate_hz': ParameterValue(rate_hz, value_type=float),
            'duration': ParameterValue(duration, value_type=float),
            'min_subscribers': ParameterValue(min_subscribers, value_type=int),
            'delay_ticks': ParameterValue(delay_ticks, value_type=int),
        }])
    # A plant with a delay runs d states ahead and needs every one answered, in order.
    every_state = PythonExpression(['"true" if int("', delay_ticks, '") > 0 else "false"'])
    controller = Node(
        package=PACKAGE, executable='controller', name='controller', output='screen',
        parameters=[params_file, {
            'answer_every_state': ParameterValue(every_state, value_type=bool)}])
    # The params file may hold a scene section (display_rate, force_scale). SCHED_IDLE only
    # in realtime: a lockstep loop may leave no CPU spare, and must still show every frame.
    idle = PythonExpression(['"true" if "', mode, '" == "realtime" else "false"'])
    scene = Node(
        package=PACKAGE, executable='scene', name='scene', output='screen',
        parameters=[params_file, {'idle_scheduling': ParameterValue(idle, value_type=bool)}],
        condition=IfCondition(view))
    return LaunchDescription([*arguments, recorder, plant, controller, scene])
