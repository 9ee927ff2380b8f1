"""
Orchestration of the ROS 2 processes: child processes, the closed loop's start, run and replay.

``processes`` (child processes), ``inputs`` (output paths, logs, the domain id) and
``progress`` are ROS-free; ``closed_loop`` uses the nodes of ``impact_sim_ros.ros`` (the
``Monitor``) for the graph waits; ``run`` and ``replay`` are the library calls behind
``impact-sim run`` (``run_closed_loop``) and ``impact-sim replay`` (``replay_log``).
"""
