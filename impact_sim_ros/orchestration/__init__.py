"""
Orchestration of the ROS 2 processes: child processes, stop signals, the closed loop's start.

``processes`` and ``signals`` are ROS-free; ``closed_loop`` uses the nodes of
``impact_sim_ros.ros`` (the ``Monitor``) for the graph waits.
"""
