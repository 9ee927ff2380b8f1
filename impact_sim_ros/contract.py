"""
The contract between the plant, the controller, the recorder and the logs, without ROS.

Every module that names a topic, a service, a message type, a joint or a shared default takes
it from here: the nodes (``impact_sim_ros.ros``), the log reader and writer
(``impact_sim_ros.bag``), the analysis, the CLI and the benchmarks. Importing it needs neither
rclpy nor the message packages, so tools that only read logs stay free of ROS.

The loop's topics:

- ``/plant/state`` (``sensor_msgs/msg/JointState``), one message per plant tick: ``name`` =
  [manipulator, wall], ``position`` = [x1, x2] [m], ``velocity`` = [x1', x2'] [m/s],
  ``effort`` = [-fw, fw] [N] (the contact force on each body), ``header.stamp`` = the
  simulation time of that state, ``header.frame_id`` = ``world``.
- ``/controller/command`` (``geometry_msgs/msg/WrenchStamped``): ``wrench.force.x`` = f [N],
  ``header.stamp`` = the stamp of the state it was computed from.
- ``/plant/applied`` (``geometry_msgs/msg/Vector3Stamped``), one message per tick: what the
  plant held over it (``impact_sim_ros.model.loop`` gives the rules): ``header.stamp`` = t_k,
  ``vector.x`` = f [N], ``vector.y`` = the newest command's delay [s] (NaN: none),
  ``vector.z`` = ``APPLIED_FRESH``, ``APPLIED_NONE`` or ``APPLIED_STALE``.
- ``/clock`` (simulation time) and ``/diagnostics``.

The live view's topics, published by the ``scene`` node (``impact_sim_ros.ros.scene_node``) at
``display_rate`` [Hz] of simulation time (default ``DEFAULT_DISPLAY_RATE``): a frame for the
first state whose stamp reaches each multiple of 1/display_rate, stamped with that state's
stamp. Both are derived from ``/plant/state`` alone (and the plant's and the controller's
parameters, for V and the set-point); the geometry is ``impact_sim_ros.analysis.scene``.

- ``/plant/markers`` (``visualization_msgs/msg/MarkerArray``), frame ``world``, SI units, +x
  from the manipulator into the wall, the bodies on the x axis (y = z = 0). Every marker has
  ``id`` 0, ``action`` ADD, ``frame_locked`` false, lifetime 0 (until replaced); by ``ns``:

  ========================  =============  ============================================
  ns                        type           what, colour (r, g, b, a)
  ========================  =============  ============================================
  ``manipulator``           CUBE           the manipulator's end, its +x face at x1;
                                           blue (0.12, 0.47, 0.71, 1)
  ``wall``                  CUBE           the wall body, its -x face (the undeformed
                                           surface, from which u = x1 - x2 is measured)
                                           at x2; orange (1.0, 0.50, 0.05, 1)
  ``wall_rest``             CUBE           the wall's surface at rest, x = 0 (k2
                                           relaxed), a thin translucent plate;
                                           grey (0.5, 0.5, 0.5, 0.35)
  ``set_point``             CUBE           the set-point x = xd, a thin plate;
                                           green (0.17, 0.63, 0.17, 0.6)
  ``contact_force``         ARROW          fw on the wall: ``points`` from (x2, 0, 0) to
                                           (x2 + force_scale fw, 0, 0); red (0.84,
                                           0.15, 0.16, 1); action DELETE while fw = 0
  ========================  =============  ============================================

  The arrow's length is ``force_scale`` [m/N] times fw (default ``DEFAULT_FORCE_SCALE``,
  0.01 m/N: 10 N is 0.1 m).
- ``/plant/energy`` (``std_msgs/msg/Float64MultiArray``): ``data`` in the order of
  ``ENERGY_FIELDS``, ``layout.dim[0]`` = (label ``ENERGY_LABEL``, size and stride
  ``len(ENERGY_FIELDS)``), ``layout.data_offset`` 0:

  ==  ========================  ===================================================
  i   field                     meaning
  ==  ========================  ===================================================
  0   ``t``                     the state's stamp [s] (the message has no header)
  1   ``V``                     the Lyapunov function (8)-(11) at the state [J]
  2   ``log10_V``               log10 V (-inf at V = 0): a plot's log axis
  3   ``damping_manipulator``   2 (c1 + Kv) x1'^2 [W]
  4   ``damping_wall``          2 c2 x2'^2 [W]
  5   ``contact_loss``          2 p H u^(3/2) u'^2 in contact, else 0 [W]
  6   ``impact_control``        2 Kf fw x1'^2 [W]
  7   ``dV_dt``                 V' = -(3 + 4 + 5 + 6) [W]
  8   ``contact``               1.0 in contact (7), else 0.0
  9   ``fw``                    the contact force of the state [N]
  ==  ========================  ===================================================

Every name can be remapped (``--ros-args -r /plant/state:=...``).
"""

from typing import Dict, NamedTuple

STATE_TOPIC = '/plant/state'
COMMAND_TOPIC = '/controller/command'
APPLIED_TOPIC = '/plant/applied'
CLOCK_TOPIC = '/clock'
DIAGNOSTICS_TOPIC = '/diagnostics'
PARAMETER_EVENTS_TOPIC = '/parameter_events'
ROSOUT_TOPIC = '/rosout'

STATE_TYPE = 'sensor_msgs/msg/JointState'
COMMAND_TYPE = 'geometry_msgs/msg/WrenchStamped'
APPLIED_TYPE = 'geometry_msgs/msg/Vector3Stamped'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
MARKERS_TOPIC = '/plant/markers'
ENERGY_TOPIC = '/plant/energy'
MARKERS_TYPE = 'visualization_msgs/msg/MarkerArray'
ENERGY_TYPE = 'std_msgs/msg/Float64MultiArray'
PARAMETER_EVENT_TYPE = 'rcl_interfaces/msg/ParameterEvent'
TOPIC_TYPES: Dict[str, str] = {
    STATE_TOPIC: STATE_TYPE,
    COMMAND_TOPIC: COMMAND_TYPE,
    APPLIED_TOPIC: APPLIED_TYPE,
    CLOCK_TOPIC: CLOCK_TYPE,
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_TYPE,
    PARAMETER_EVENTS_TOPIC: PARAMETER_EVENT_TYPE,
    MARKERS_TOPIC: MARKERS_TYPE,
    ENERGY_TOPIC: ENERGY_TYPE,
}

# The plant node's services (``~/pause``, ``~/reset`` of the node named ``plant``).
PLANT_NODE = '/plant'
CONTROLLER_NODE = '/controller'
SCENE_NODE = '/scene'
PAUSE_SERVICE = '/plant/pause'
RESET_SERVICE = '/plant/reset'

JOINT_NAMES = ('manipulator', 'wall')
FRAME = 'world'

# vector.z of /plant/applied.
APPLIED_FRESH = 0
APPLIED_NONE = 1
APPLIED_STALE = 2
APPLIED_CODES = {APPLIED_FRESH: 'fresh', APPLIED_NONE: 'none', APPLIED_STALE: 'stale'}


class QosSpec(NamedTuple):
    """A topic's QoS as plain data (``impact_sim_ros.ros.messages`` makes the rclpy profile)."""

    depth: int
    reliable: bool = True
    transient_local: bool = False


# Reliable and deep enough for 0.2 s at 5 kHz: a subscriber that stalls for the 80 ms that an
# rclpy timer occasionally does loses nothing.
LOOP_QOS = QosSpec(depth=1000)
CLOCK_QOS = QosSpec(depth=1000)
# The largest fixed delay of the lockstep plant [ticks]: d + 1 states wait for their answers,
# and the reliable keep-last queues of LOOP_QOS must hold them all.
MAX_DELAY_TICKS = LOOP_QOS.depth - 1
# The scene node's state subscription: 1 s of states at 1 kHz may wait for its next poll (its
# process runs at a lower priority, and a busy machine may hold it back that long).
# Reliable: a best-effort reader lost the first state of a lockstep run (its side of the
# match came after the plant's first write), so frame 0 was missing. Keep-last on both sides:
# the plant's writer never blocks on it (benchmarks/bench_scene.py measures the cost).
SCENE_STATE_QOS = QosSpec(depth=1000)

# The MCAP metadata records the recorder writes beside rosbag2's.
PARAMETERS_METADATA = 'impact_sim_ros.parameters'
COUNTS_METADATA = 'impact_sim_ros.message_counts'
# rosbag2's own metadata record (its serialized metadata.yaml), which the recorder writes too.
ROSBAG2_METADATA = 'rosbag2'

# Shared parameter defaults: the plant declares them, the analysis assumes them for a log that
# does not carry them.
DEFAULT_RATE_HZ = 1000.0
# Commands silent for this long are an outage [s of simulation time].
DEFAULT_COMMAND_TIMEOUT = 0.05
# The realtime plant's bound on a command's delay [s of simulation time]: 5 ticks at 1 kHz.
DEFAULT_MAX_COMMAND_DELAY = 0.005

# The live view (the scene node): frames per second of simulation time, and the contact
# arrow's length per newton [m/N].
DEFAULT_DISPLAY_RATE = 30.0
DEFAULT_FORCE_SCALE = 0.01
MARKER_NAMESPACES = ('manipulator', 'wall', 'wall_rest', 'set_point', 'contact_force')
ENERGY_FIELDS = ('t', 'V', 'log10_V', 'damping_manipulator', 'damping_wall', 'contact_loss',
                 'impact_control', 'dV_dt', 'contact', 'fw')
ENERGY_LABEL = ','.join(ENERGY_FIELDS)
