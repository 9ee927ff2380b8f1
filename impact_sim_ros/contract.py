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
PARAMETER_EVENT_TYPE = 'rcl_interfaces/msg/ParameterEvent'
TOPIC_TYPES: Dict[str, str] = {
    STATE_TOPIC: STATE_TYPE,
    COMMAND_TOPIC: COMMAND_TYPE,
    APPLIED_TOPIC: APPLIED_TYPE,
    CLOCK_TOPIC: CLOCK_TYPE,
    DIAGNOSTICS_TOPIC: DIAGNOSTICS_TYPE,
    PARAMETER_EVENTS_TOPIC: PARAMETER_EVENT_TYPE,
}

# The plant node's services (``~/pause``, ``~/reset`` of the node named ``plant``).
PLANT_NODE = '/plant'
CONTROLLER_NODE = '/controller'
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
