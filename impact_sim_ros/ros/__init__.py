"""
The ROS 2 nodes of impact_sim_ros: thin wrappers around the ROS-free core.

Importing this package limits OpenBLAS to one thread (unless ``OPENBLAS_NUM_THREADS`` is set):
a node's matrices are 4 x 4, and OpenBLAS's worker threads, which wait for work by spinning
and run at normal priority, stalled the plant's ticks by 5-120 ms (a SCHED_FIFO tick waiting
for a worker that the scheduler does not run). It must happen before NumPy is imported.
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
