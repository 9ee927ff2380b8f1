"""
Parameter studies: the closed loop simulated offline at every point of a cartesian grid.

The engine is pure Python (no rclpy) and runs without Dask except in ``runner`` and
``cluster``:

``grid``
    The axes ``NAME=START:STOP:COUNT`` over plant, controller and initial-state parameters, the
    points in row-major order and the scenario of each point.
``points``
    One point or one batch of points evaluated: validation, simulation and a table row, with a
    point that fails recorded with its error.
``metrics``
    The figures of one simulated trajectory (Lyapunov verdict, settling, impacts, dissipation).
``table``
    The CSV table, one row per point in index order.
``runner``
    Batches of points on a Dask client: bounded in flight, retried when a worker dies, handed
    back in index order.
``cluster``
    The Dask client: a ``LocalCluster`` started and stopped here, or an existing scheduler.
``slices``
    The cells of the heatmaps: for every pair of axes, the other axes held at a slice (the
    drawing is ``impact_sim_ros.plotting.heatmap``'s).
``summary``
    The JSON summary: grid, counts, wall time, best points, files.
"""
