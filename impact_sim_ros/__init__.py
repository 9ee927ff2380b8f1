"""
impact_sim_ros: a manipulator colliding with a deformable wall (Shoji, Inaba, Fukuda 1992).

The Python API, without ROS::

    from impact_sim_ros import analyze, preset, read_log, simulate

    result = simulate(preset(3), duration=20.0, control='sampled', sample_rate=1000.0)
    print(analyze(result).summary())           # the verdict of the sampled loop's V
    print(analyze(read_log('runs/a/recording.mcap')).verdict)

Each name is imported on first use (PEP 562), so that importing the package stays as cheap as
the nodes' entry points need it to be. ``doc/ARCHITECTURE.md`` describes the layers below.
"""

from impact_sim_ros.lazy import lazy_names

# Public name -> the module that is its one home.
_HOMES = {
    'simulate': 'model.simulation', 'SimulationResult': 'model.simulation',
    'preset': 'model.scenario', 'load_scenario': 'model.scenario', 'Scenario': 'model.scenario',
    'CASES': 'model.scenario',
    'PlantParams': 'model.params', 'ControllerGains': 'model.params',
    'InitialState': 'model.params',
    'read_log': 'bag.reader', 'RecordedLog': 'bag.reader',
    'analyze': 'analysis', 'Analysis': 'analysis.report', 'Trajectory': 'analysis.trajectory',
    'sweep': 'sweeps.study', 'SweepResult': 'sweeps.study', 'Grid': 'sweeps.grid',
    'Axis': 'sweeps.grid', 'Settings': 'sweeps.points',
    'ImpactSimError': 'errors',
}
__getattr__, __dir__, __all__ = lazy_names(__name__, _HOMES)
