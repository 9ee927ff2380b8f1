"""
The scene node as a process beside the closed loop (see ros_helpers.py).

It follows the loop's parameters, refuses bad ones with the rule, shows nothing before the
nodes it follows have answered, and runs every thread with SCHED_IDLE unless told not to.
"""

import os

from impact_sim_ros.contract import ENERGY_FIELDS, ENERGY_TOPIC, MARKERS_TOPIC, STATE_TOPIC
from impact_sim_ros.orchestration.closed_loop import missing_endpoints, SCENE_ENDPOINTS
import pytest
from ros_helpers import config_file, start_closed_loop, thread_scheduling
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

pytestmark = pytest.mark.ros

FIELD = {name: index for index, name in enumerate(ENERGY_FIELDS)}


def _set_point(message):
    return next(marker.pose.position.x for marker in message.markers if marker.ns == 'set_point')


def _start_scene(ros, *arguments):
    markers = ros.record(MarkerArray, MARKERS_TOPIC, 100)
    energy = ros.record(Float64MultiArray, ENERGY_TOPIC, 100)
    scene = ros.start('scene', ['--ros-args', *arguments])

    def ready():
        return not missing_endpoints(ros.node, SCENE_ENDPOINTS, [
            ('the probe matched to the scene on markers', markers.subscription),
            ('the probe matched to the scene on energy', energy.subscription)])
    return scene, markers, energy, ready


def test_the_scene_follows_the_controllers_set_point_live(ros):
    # At nice 10: with SCHED_IDLE a machine whose cores are taken (CI beside other work) leaves
    # the scene no CPU, and it shows fewer frames, as it should; this test counts them.
    _, markers, energy, ready = _start_scene(ros, '-p', 'idle_scheduling:=false')
    start_closed_loop(ros, config_file(5), mode='realtime', ready=ready)
    ros.wait_until(lambda: len(markers) >= 3, 20.0, 'three frames')
    assert _set_point(markers.messages[-1].message) == 0.3  # case 5's xd, from /controller
    controller = ros.parameter_client('/controller')
    assert ros.set_parameter(controller, 'xd', 0.1).successful
    seen = len(markers)
    ros.wait_until(lambda: any(_set_point(message) == 0.1 for message in markers.since(seen)),
                   10.0, 'a frame with the new set-point')
    # Realtime: 30 frames per second of simulation time, which is wall time here.
    frames = [entry.message for entry in energy.messages]
    t = [message.data[FIELD['t']] for message in frames]
    assert all(later > earlier for earlier, later in zip(t, t[1:]))
    assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(30.0, rel=0.1), t


def test_the_scene_refuses_a_display_rate_that_is_not_positive(ros):
    _, _, _, ready = _start_scene(ros)
    start_closed_loop(ros, config_file(3), mode='lockstep', ready=ready)
    scene = ros.parameter_client('/scene')
    result = ros.set_parameter(scene, 'display_rate', 0.0)
    assert not result.successful and result.reason == 'display_rate = 0.0 must be > 0'
    result = ros.set_parameter(scene, 'Kp', -20.0)  # k1 + Kp <= 0: no V
    assert not result.successful and '(13)' in result.reason, result.reason
    assert ros.set_parameter(scene, 'display_rate', 10.0).successful
    assert ros.get_parameter(scene, 'display_rate') == 10.0


def test_the_scene_shows_nothing_until_the_nodes_it_follows_answer(ros):
    scene, markers, _, _ = _start_scene(ros, '-p', 'controller_node:=/nobody')
    ros.spin_for(2.0)
    assert ros.node.count_publishers(MARKERS_TOPIC) == 0
    assert scene.alive()


def test_a_bad_start_parameter_ends_the_scene_with_one_line(ros):
    scene = ros.start('scene', ['--ros-args', '-p', 'force_scale:=-1.0'])
    scene.expected_running = False
    ros.wait_until(lambda: not scene.alive(), 20.0, 'the scene to exit')
    assert scene.process.returncode == 1
    assert 'scene: error: force_scale = -1.0 must be > 0' in scene.log()


@pytest.mark.parametrize('arguments, expected', [
    ((), {os.SCHED_IDLE}),
    (('-p', 'idle_scheduling:=false'), {(os.SCHED_OTHER, 10)}),
])
def test_every_thread_of_the_scene_yields_to_the_loop(ros, arguments, expected):
    scene = ros.start('scene', ['--ros-args', *arguments])
    # Its state subscription is made after the scheduling is set.
    ros.wait_until(lambda: ros.node.count_subscribers(STATE_TOPIC) >= 1, 20.0,
                   "the scene's state subscription")
    threads = thread_scheduling(scene.pid)
    assert len(threads) > 3  # the middleware's threads too
    if expected == {os.SCHED_IDLE}:  # a nice value does not count there
        assert {policy for policy, _ in threads.values()} == expected, threads
    else:
        assert set(threads.values()) == expected, threads
