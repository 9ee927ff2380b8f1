"""
A complete experiment (plant, gains, initial state), Table 1's presets and ROS parameter files.

A parameter file is the one ``ros2 run ... --ros-args --params-file`` reads::

    plant:
      ros__parameters:
        m1: 1.0   # ... k1 c1 m2 k2 c2 H p x1_0 v1_0 x2_0 v2_0
    controller:
      ros__parameters:
        Kp: 15.0  # ... Kv Kf xd

Node-only parameters (``rate_hz``, ``mode``, ...) may stand in the same sections; the core
ignores the names listed in ``NODE_ONLY_PARAMETERS`` and rejects any other unknown name.
"""

from dataclasses import dataclass, field
import os
from typing import Dict, Mapping, Tuple

from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.params import ControllerGains, InitialState, PlantParams, require_real
import yaml

PLANT_SECTION = 'plant'
CONTROLLER_SECTION = 'controller'
INITIAL_STATE_NAMES = {'x1_0': 'x1', 'v1_0': 'v1', 'x2_0': 'x2', 'v2_0': 'v2'}

# Parameters that the ROS nodes own and the offline core has no use for.
NODE_ONLY_PARAMETERS = {
    PLANT_SECTION: {'rate_hz', 'mode', 'command_timeout', 'max_force', 'use_sim_time',
                    'diagnostics_period', 'publish_clock'},
    CONTROLLER_SECTION: {'allow_unstable', 'use_sim_time', 'k1', 'c1'},
}


@dataclass(frozen=True)
class Scenario:
    """Everything a simulation needs besides the duration and the control mode."""

    plant: PlantParams
    gains: ControllerGains
    initial: InitialState
    name: str = field(default='custom', compare=False)

    def to_ros_parameters(self) -> Dict[str, Dict[str, Dict[str, float]]]:
        """Return the scenario as a ROS 2 parameter file mapping (sections plant, controller)."""
        plant = dict(self.plant.to_dict())
        for file_name, field_name in INITIAL_STATE_NAMES.items():
            plant[file_name] = getattr(self.initial, field_name)
        return {
            PLANT_SECTION: {'ros__parameters': plant},
            CONTROLLER_SECTION: {'ros__parameters': self.gains.to_dict()},
        }

    def to_yaml(self) -> str:
        header = f'# impact_sim_ros scenario: {self.name}\n'
        return header + yaml.safe_dump(self.to_ros_parameters(), sort_keys=False)


_TABLE1_COMMON = {'m1': 1.0, 'k1': 10.0, 'm2': 10.0, 'k2': 300.0, 'H': 1.0e4}
# Table 1: (c1, c2, Kp, Kv, p, xd) per case; Kf is not given in the paper and is 0.
_TABLE1_ROWS = {
    1: (0.0, 0.0, 15.0, 0.0, 0.0, 0.0),
    2: (0.0, 0.0, 15.0, 0.0, 1.0, 0.0),
    3: (0.2, 0.5, 15.0, 3.0, 0.1, 0.0),
    4: (0.2, 0.5, 15.0, 3.0, 1.0, 0.0),
    5: (0.2, 0.5, 15.0, 3.0, 0.1, 0.3),
}
CASES: Tuple[int, ...] = tuple(sorted(_TABLE1_ROWS))
# MODEL.md: the manipulator starts at rest 0.1 m from the wall.
PRESET_INITIAL_STATE = InitialState(x1=-0.1, v1=0.0, x2=0.0, v2=0.0)


def preset(case: int) -> Scenario:
    """Table 1's case ``case`` (1..5) with the initial state of MODEL.md."""
    if isinstance(case, bool) or case not in _TABLE1_ROWS:
        raise ParameterError(f'case = {case!r} must be one of {", ".join(map(str, CASES))}')
    c1, c2, Kp, Kv, p, xd = _TABLE1_ROWS[case]
    return Scenario(
        plant=PlantParams(c1=c1, c2=c2, p=p, **_TABLE1_COMMON),
        gains=ControllerGains(Kp=Kp, Kv=Kv, Kf=0.0, xd=xd),
        initial=PRESET_INITIAL_STATE,
        name=f'case{case}',
    )


def _section(document: Mapping, name: str, path: str) -> Dict[str, object]:
    # ROS accepts a node name with or without a leading slash, and '/**' for all nodes.
    for key in (name, '/' + name):
        if key in document:
            node = document[key]
            break
    else:
        raise ParameterError(f'{path}: missing section {name!r} (with ros__parameters)')
    if not isinstance(node, Mapping) or not isinstance(node.get('ros__parameters'), Mapping):
        raise ParameterError(f'{path}: section {name!r} must hold a ros__parameters mapping')
    values = dict(node['ros__parameters'])
    shared = document.get('/**', {})
    if isinstance(shared, Mapping) and isinstance(shared.get('ros__parameters'), Mapping):
        values = {**shared['ros__parameters'], **values}
    for ignored in NODE_ONLY_PARAMETERS[name]:
        values.pop(ignored, None)
    return values


def scenario_from_mapping(document: Mapping, *, path: str = '<mapping>') -> Scenario:
    """Build a scenario from a parsed ROS 2 parameter file; errors name ``path`` and the field."""
    if not isinstance(document, Mapping):
        raise ParameterError(f'{path}: a parameter file must be a mapping of node sections')
    plant_values = _section(document, PLANT_SECTION, path)
    where = f'{path}: {PLANT_SECTION}'
    initial_values = {}
    for file_name, field_name in INITIAL_STATE_NAMES.items():
        if file_name not in plant_values:
            raise ParameterError(f'{where}: missing parameter {file_name}')
        try:
            initial_values[field_name] = require_real(file_name, plant_values.pop(file_name))
        except ValueError as error:
            raise ParameterError(f'{where}: {error}') from None
    plant = PlantParams.from_mapping(plant_values, where=where)
    initial = InitialState(**initial_values)
    controller_values = _section(document, CONTROLLER_SECTION, path)
    controller_values.setdefault('Kf', 0.0)
    controller_values.setdefault('xd', 0.0)
    gains = ControllerGains.from_mapping(
        controller_values, where=f'{path}: {CONTROLLER_SECTION}')
    name = os.path.splitext(os.path.basename(path))[0]
    return Scenario(plant=plant, gains=gains, initial=initial, name=name)


def load_scenario(path: str) -> Scenario:
    """Read a ROS 2 parameter file (see the module docstring)."""
    try:
        with open(path, encoding='utf-8') as stream:
            document = yaml.safe_load(stream)
    except OSError as error:
        raise ParameterError(f'{path}: cannot read: {error.strerror}') from None
    except yaml.YAMLError as error:
        raise ParameterError(f'{path}: not valid YAML: {error}'.splitlines()[0]) from None
    return scenario_from_mapping(document, path=path)
