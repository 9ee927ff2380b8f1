"""The public Python API of ``impact_sim_ros`` (README, "Python API"): every name, and a use."""

import subprocess
import sys

import impact_sim_ros
import pytest

DATA_LOG = 'test/data/case3-lockstep.mcap'


def test_every_public_name_resolves_to_its_home():
    for name in impact_sim_ros.__all__:
        value = getattr(impact_sim_ros, name)
        assert value is not None, name
    assert set(impact_sim_ros.__all__) <= set(dir(impact_sim_ros))
    with pytest.raises(AttributeError, match='no attribute'):
        impact_sim_ros.no_such_name


def test_importing_the_package_loads_nothing_heavy():
    """The nodes' entry points import the package before their signal handlers are in place."""
    code = ('import sys, impact_sim_ros; '
            'print(sorted(m for m in ("numpy", "scipy", "rclpy", "mcap") if m in sys.modules))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60, check=True)
    assert result.stdout.strip() == '[]'


def test_simulate_and_analyze_a_sampled_run():
    from impact_sim_ros import analyze, preset, simulate

    result = simulate(preset(3), duration=2.0, control='sampled', sample_rate=1000.0)
    analysis = analyze(result)
    assert analysis.verdict == 'decrease'
    assert analysis.V_end < analysis.V0


def test_read_and_analyze_a_log(request):
    from impact_sim_ros import analyze, read_log, Trajectory

    log = read_log(str(request.config.rootpath / DATA_LOG))
    trajectory = Trajectory.from_log(log)
    assert analyze(trajectory).to_json() == analyze(log).to_json()
    assert analyze(log).verdict == 'decrease'


def test_bad_input_raises_the_root_error():
    from impact_sim_ros import ImpactSimError, preset

    with pytest.raises(ImpactSimError, match='case = 9 must be one of'):
        preset(9)


def test_sweep_is_the_library_call(tmp_path):
    from impact_sim_ros import Grid, preset, Settings, sweep

    study = sweep(preset(3), Grid.parse(['Kv=1:10:2', 'p=0:1:2']), folder=str(tmp_path / 'kv'),
                  settings=Settings(duration=0.5), workers=1)
    assert study.status == 'complete' and study.rows == 4
    assert study.summary['verdicts'] == {'decrease': 4}


def test_a_bad_grid_raises_the_parameter_error():
    from impact_sim_ros import Grid
    from impact_sim_ros.errors import ParameterError

    with pytest.raises(ParameterError, match='a sweep needs at least 2 axes'):
        Grid.parse(['Kv=1:10:2'])
