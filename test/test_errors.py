"""One root for the errors a user can cause: a CLI verb and a node report it; a bug stays loud."""

import inspect
import subprocess
import sys

from impact_sim_ros import errors
from impact_sim_ros.cli import main as cli_main
from impact_sim_ros.errors import ImpactSimError, LogError, ParameterError
from impact_sim_ros.model.params import PlantParams
import pytest
from ros_helpers import node_environment

SPIN = """
import sys
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.ros.support import spin_node


def factory():
    raise {error}('m1 = -1.0 must be > 0')


sys.exit(spin_node(factory, 'plant', args=[]))
"""


def test_every_public_error_derives_from_the_root():
    classes = [value for _, value in inspect.getmembers(errors, inspect.isclass)
               if value.__module__ == errors.__name__]
    assert sorted(cls.__name__ for cls in classes) == sorted(
        name for name in errors.__all__ if name[0].isupper())
    for cls in classes:
        assert issubclass(cls, ImpactSimError), cls


def test_a_bad_parameter_raises_the_parameter_error_naming_the_field():
    with pytest.raises(ParameterError, match=r'm1 = -1.0 must be > 0'):
        PlantParams(m1=-1.0, k1=10.0, c1=1.0, m2=1.0, k2=10.0, c2=1.0, H=1e4, p=1.0)


@pytest.mark.parametrize('raised, code, line', [
    (LogError('run.mcap: not an MCAP file'), 2,
     'impact-sim analyze: error: run.mcap: not an MCAP file'),
    (ParameterError('Kp = nan must be finite'), 2,
     'impact-sim analyze: error: Kp = nan must be finite'),
])
def test_a_verb_maps_the_root_to_exit_2_and_one_line(monkeypatch, capsys, raised, code, line):
    def fail(args):
        raise raised

    monkeypatch.setattr(cli_main.analyze, 'run', fail)
    assert cli_main.main(['analyze', 'run.mcap']) == code
    assert capsys.readouterr().err.splitlines() == [line]


def test_a_bug_in_a_verb_stays_a_traceback(monkeypatch):
    def bug(args):
        raise ValueError('a bug, not bad input')

    monkeypatch.setattr(cli_main.analyze, 'run', bug)
    with pytest.raises(ValueError, match='a bug'):
        cli_main.main(['analyze', 'run.mcap'])


@pytest.mark.parametrize('error, code, expected', [
    ('ParameterError', 1, 'plant: error: m1 = -1.0 must be > 0'),
    ('ValueError', 1, 'Traceback (most recent call last):'),
])
def test_a_node_reports_bad_input_in_one_line_and_a_bug_with_its_traceback(error, code,
                                                                           expected):
    result = subprocess.run([sys.executable, '-c', SPIN.format(error=error)],
                            env=node_environment(), capture_output=True, text=True, timeout=60)
    assert result.returncode == code, result.stderr
    lines = result.stderr.strip().splitlines()
    if error == 'ParameterError':
        assert lines == [expected]
    else:
        assert lines[0] == expected and lines[-1] == 'ValueError: m1 = -1.0 must be > 0'
