"""The parameters of a recorded run: the start set and a segment per parameter change."""

from dataclasses import dataclass
import math
from typing import Dict, List, Tuple

from impact_sim_ros.errors import AnalysisError
from impact_sim_ros.model.params import ControllerGains, PlantParams
import numpy as np

_CONTROLLER_DEFAULTS = {'Kf': 0.0, 'xd': 0.0}


@dataclass(frozen=True)
class Segment:
    """Samples ``start`` .. ``stop - 1`` analysed with one set of parameters."""

    index: int
    start: int
    stop: int
    t_start: float
    t_end: float
    plant: PlantParams
    gains: ControllerGains
    changes: Tuple[str, ...] = ()


def _number(key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise AnalysisError(f'parameter {key} = {value!r} is not a number')
    return float(value)


def _initial_parameters(values: Dict[str, object], scenario):
    """(plant, gains, source) from the metadata or the scenario."""
    if scenario is not None:
        return scenario.plant, scenario.gains, 'scenario'
    if not values:
        raise AnalysisError('the log has no impact_sim_ros.parameters metadata; give the '
                            'parameters (--params-file)')
    plant_names = PlantParams.names()
    missing = [f'plant.{name}' for name in plant_names if f'plant.{name}' not in values]
    missing += [f'controller.{name}' for name in ControllerGains.names()
                if f'controller.{name}' not in values and name not in _CONTROLLER_DEFAULTS]
    if missing:
        raise AnalysisError(f'the log\'s parameters lack {", ".join(missing)}; give the '
                            'parameters (--params-file)')
    try:
        plant = PlantParams(**{name: _number(f'plant.{name}', values[f'plant.{name}'])
                               for name in plant_names})
        gains = ControllerGains(**{
            name: _number(f'controller.{name}',
                          values.get(f'controller.{name}', _CONTROLLER_DEFAULTS.get(name)))
            for name in ControllerGains.names()})
    except ValueError as error:
        raise AnalysisError(f"the log's parameters are invalid: {error}") from None
    return plant, gains, 'log metadata'


def _segments(log, plant: PlantParams, gains: ControllerGains,
              warnings: List[str]) -> List[Segment]:
    """Split the samples at every parameter change that changes a value."""
    states = log.states
    n = len(states)
    current: Dict[str, object] = dict(log.parameters.initial)
    current.update({f'plant.{k}': v for k, v in plant.to_dict().items()})
    current.update({f'controller.{k}': v for k, v in gains.to_dict().items()})
    model_keys = ({f'plant.{k}' for k in PlantParams.names()}
                  | {f'controller.{k}' for k in ControllerGains.names()})
    log_times = np.maximum.accumulate(states.log_time_ns)
    segments: List[Segment] = []
    start, notes = 0, []
    for change in log.parameters.changes:
        section = change.node.rstrip('/').split('/')[-1]
        key = f'{section}.{change.name}'
        if key in current and current[key] == change.value:
            continue
        if key not in current and key not in model_keys:
            # A node parameter the start record does not list (declared later): no change of
            # anything the analysis knows, so no new segment.
            current[key] = change.value
            continue
        new_plant, new_gains = plant, gains
        if key in model_keys:
            try:
                value = _number(key, change.value)
                if key.startswith('plant.'):
                    new_plant = plant.replace(**{change.name: value})
                else:
                    new_gains = gains.replace(**{change.name: value})
            except ValueError as error:
                warnings.append(f'ignored the parameter change {key} = {change.value!r} at '
                                f'log time {change.t_log:.6f} s: {error}')
                continue
        current[key] = change.value
        note = f'{key} = {change.value!r}'
        index = int(np.searchsorted(log_times, change.log_time_ns, side='right'))
        if index >= n:
            warnings.append(f'parameter change {note} after the last state: no effect here')
            continue
        if index > start:
            segments.append(_segment(len(segments), start, index, states, plant, gains, notes))
            start, notes = index, []
        notes.append(note)
        plant, gains = new_plant, new_gains
    segments.append(_segment(len(segments), start, n, states, plant, gains, notes))
    return segments


def _segment(index, start, stop, states, plant, gains, notes) -> Segment:
    return Segment(index=index, start=start, stop=stop, t_start=float(states.t[start]),
                   t_end=float(states.t[stop - 1]), plant=plant, gains=gains,
                   changes=tuple(notes))


def _float_parameter(values: Dict[str, object], key: str, default: float) -> float:
    value = values.get(key)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return default
