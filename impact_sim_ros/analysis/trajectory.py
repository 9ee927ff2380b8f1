"""
The input of every check: a trajectory, from a recorded log or a sampled-control simulation.

``Trajectory.from_log`` takes a ``RecordedLog`` (``bag.reader``): its states, its commands and
``/plant/applied``, the parameters of its ``impact_sim_ros.parameters`` metadata (or of a given
scenario, which wins) and a new segment at every parameter change on ``/parameter_events``.
``Trajectory.from_simulation`` takes a ``SimulationResult`` of sampled control as the lockstep
run the ROS loop would record: one state per output sample and the command it answered (the
force held from it on), stamped with the sample time. A loop of delay d > 0 is the run of a plant
that holds each command d ticks after its state: the commands are the law at each state, and
``/plant/applied`` says what each tick held (code none and f = 0 while k < d, then fresh with
the delay d ticks), as a plant node records it.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, List, Optional, Tuple

from impact_sim_ros.bag.reader import (
    AppliedSamples, CommandSamples, no_applied, ParameterChange, RecordedLog)
from impact_sim_ros.contract import APPLIED_FRESH, APPLIED_NONE, DEFAULT_COMMAND_TIMEOUT
from impact_sim_ros.errors import AnalysisError
from impact_sim_ros.model.params import ControllerGains, PlantParams
from impact_sim_ros.model.simulation import SimulationResult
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


@dataclass(frozen=True)
class Trajectory:
    """
    The states of a run, the commands and held forces, the parameters of each segment.

    Attributes
    ----------
    t, x1, v1, x2, v2, fw : numpy.ndarray
        Time [s] (simulation time, ``stamp_ns / 1e9``), the state [m, m/s] and the contact force
        [N] of every sample, in stamp order.
    stamp_ns, log_time_ns : numpy.ndarray of int64
        Each state's stamp and the time it was received (the log time; a simulation's stamp).
    commands : CommandSamples
        The commands, each stamped with the state it answers.
    applied : AppliedSamples
        The force the plant held in each tick and its freshness code (``/plant/applied``);
        empty when not recorded.
    segments : tuple of Segment
        The samples split at every parameter change, with the parameters of each part.
    source : str
        Where the start parameters come from: ``'log metadata'`` or ``'scenario'``.
    mode : str or None
        ``plant.mode``, ``'lockstep'`` or ``'realtime'`` (None if not known).
    rate_hz : float
        The plant's tick rate [Hz] (NaN if not known).
    command_timeout : float
        The plant's ``command_timeout`` [s] (the node's default if not known).
    changes : tuple of ParameterChange
        The parameter changes as recorded.
    path, profile, library : str
        The log file and its MCAP header (``'<simulation>'``, '' and '' for a simulation).
    truncated : bool
        Whether the log ended before its data section.
    counts : dict of str to int
        Messages per topic, as read.
    decode : dict
        Per decoded topic, ``DecodeStats``.
    warnings : tuple of str
        The reader's, then those of the parameter changes.

    """

    t: np.ndarray = field(repr=False)
    x1: np.ndarray = field(repr=False)
    v1: np.ndarray = field(repr=False)
    x2: np.ndarray = field(repr=False)
    v2: np.ndarray = field(repr=False)
    fw: np.ndarray = field(repr=False)
    stamp_ns: np.ndarray = field(repr=False)
    log_time_ns: np.ndarray = field(repr=False)
    commands: CommandSamples = field(repr=False)
    applied: AppliedSamples = field(repr=False)
    segments: Tuple[Segment, ...]
    source: str
    mode: Optional[str]
    rate_hz: float
    command_timeout: float
    changes: Tuple[ParameterChange, ...] = ()
    path: str = '<simulation>'
    profile: str = ''
    library: str = ''
    truncated: bool = False
    counts: Dict[str, int] = field(default_factory=dict)
    decode: Dict[str, object] = field(default_factory=dict)
    warnings: Tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def realtime(self) -> bool:
        """Whether the plant ran in realtime mode (else lockstep, or not known)."""
        return self.mode == 'realtime'

    @classmethod
    def from_log(cls, log: RecordedLog, scenario=None) -> 'Trajectory':
        """
        Return the trajectory of a recorded log.

        Parameters
        ----------
        log : RecordedLog
            From ``read_log``.
        scenario : Scenario, optional
            Plant and gains to use instead of the log's start parameters (parameter changes in
            the log still apply on top).

        Raises
        ------
        AnalysisError
            If the log has fewer than 2 states, or no usable parameters and no scenario is
            given.

        """
        states = log.states
        n = len(states)
        if n < 2:
            raise AnalysisError(f'{log.path}: only {n} usable state(s); the analysis needs 2')
        warnings = list(log.warnings)
        values = log.parameters.initial
        plant, gains, source = _initial_parameters(values, scenario)
        mode = values.get('plant.mode')
        segments = _segments(log, plant, gains, warnings)
        return cls(
            t=states.t, x1=states.x1, v1=states.v1, x2=states.x2, v2=states.v2, fw=states.fw,
            stamp_ns=states.stamp_ns, log_time_ns=states.log_time_ns, commands=log.commands,
            applied=log.applied, segments=tuple(segments), source=source,
            mode=mode if isinstance(mode, str) else None,
            rate_hz=_float_parameter(values, 'plant.rate_hz', math.nan),
            command_timeout=_float_parameter(values, 'plant.command_timeout',
                                             DEFAULT_COMMAND_TIMEOUT),
            changes=tuple(log.parameters.changes), path=log.path, profile=log.profile,
            library=log.library, truncated=log.truncated, counts=dict(log.counts),
            decode=dict(log.decode), warnings=tuple(warnings))

    @classmethod
    def from_simulation(cls, result: SimulationResult, scenario=None) -> 'Trajectory':
        """
        Return a sampled-control simulation as the lockstep run the ROS loop would record.

        Parameters
        ----------
        result : SimulationResult
            Of sampled control, output at the controller's ticks (``output_rate =
            sample_rate``): each sample's ``f`` is the force held from it on.
        scenario : Scenario, optional
            Plant and gains to use instead of the result's.

        Raises
        ------
        AnalysisError
            If ``result`` is of continuous control (no force is held) or has fewer than 2
            samples.

        """
        if result.control != 'sampled':
            raise AnalysisError(f'a {result.control}-control simulation holds no force: the '
                                'held-force check needs sampled control')
        n = result.t.size
        if n < 2:
            raise AnalysisError(f'<simulation>: only {n} sample(s); the analysis needs 2')
        scenario = result.scenario if scenario is None else scenario
        stamp = np.round(result.t * 1e9).astype(np.int64)
        t = stamp / 1e9
        segment = _segment(0, 0, n, t, scenario.plant, scenario.gains, [])
        commands, applied = result.f, no_applied()
        if result.delay:
            commands, applied = result.law, _delayed_applied(result, stamp, t)
        return cls(
            t=t, x1=result.x1, v1=result.v1, x2=result.x2, v2=result.v2, fw=result.fw,
            stamp_ns=stamp, log_time_ns=stamp,
            commands=CommandSamples(stamp_ns=stamp, t=t, f=commands, log_time_ns=stamp),
            applied=applied, segments=(segment,), source='scenario', mode='lockstep',
            rate_hz=float(result.sample_rate), command_timeout=DEFAULT_COMMAND_TIMEOUT)


def _delayed_applied(result: SimulationResult, stamp: np.ndarray,
                     t: np.ndarray) -> AppliedSamples:
    """Return what each tick of a delayed sampled simulation held, as ``/plant/applied``."""
    ticks, delay = stamp.size - 1, result.delay
    answered = np.arange(ticks) - delay
    held = answered >= 0
    delay_s = np.full(ticks, np.nan)
    delay_s[held] = (stamp[:ticks][held] - stamp[answered[held]]) / 1e9
    return AppliedSamples(
        stamp_ns=stamp[:ticks], t=t[:ticks], f=result.f[:ticks], delay_s=delay_s,
        code=np.where(held, APPLIED_FRESH, APPLIED_NONE).astype(np.int64),
        log_time_ns=stamp[:ticks])


def trajectory_of(source, scenario=None) -> Trajectory:
    """
    Return ``source`` as a ``Trajectory``: a Trajectory, a RecordedLog or a SimulationResult.

    ``scenario`` replaces the start parameters of a log or a simulation; a Trajectory has its
    own, so it takes none.
    """
    if isinstance(source, Trajectory):
        if scenario is not None:
            raise TypeError('a Trajectory has its parameters: give the scenario to '
                            'Trajectory.from_log or from_simulation')
        return source
    if isinstance(source, SimulationResult):
        return Trajectory.from_simulation(source, scenario)
    if isinstance(source, RecordedLog):
        return Trajectory.from_log(source, scenario)
    raise TypeError(f'cannot analyse a {type(source).__name__}: give a Trajectory, a '
                    'RecordedLog or a SimulationResult')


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
            segments.append(_segment(len(segments), start, index, states.t, plant, gains, notes))
            start, notes = index, []
        notes.append(note)
        plant, gains = new_plant, new_gains
    segments.append(_segment(len(segments), start, n, states.t, plant, gains, notes))
    return segments


def _segment(index, start, stop, t, plant, gains, notes) -> Segment:
    return Segment(index=index, start=start, stop=stop, t_start=float(t[start]),
                   t_end=float(t[stop - 1]), plant=plant, gains=gains,
                   changes=tuple(notes))


def _float_parameter(values: Dict[str, object], key: str, default: float) -> float:
    value = values.get(key)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return default
