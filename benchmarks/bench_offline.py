"""
Offline benchmark: our integrator against SciPy's DOP853 with events, and the sampled tick cost.

``run()`` returns figures named ``offline.*`` (see ``run_all.py`` for the targets):

- per case 1..5 (20 s each): wall times (median of ``REPEATS``, back to back with the garbage
  collector off as ``timeit`` does; with events only also the fastest repeat and the median
  of runs each after a full collection, caches cold), speedups, final-state errors
  against a tight SciPy reference, the reference's disagreement with our own tight run, and
  work counters;
- case 1: the drift of V, which is constant in that case;
- the cost of one 1 ms tick of sampled control, ``Plant.step`` (the compiled kernel's tick)
  called once per tick as the ROS plant node calls it, out of contact and in contact;
- the wall time of a whole 20 s sampled simulation of case 3 at 1 kHz, and of a sweep's sampled
  point (output at the ticks, delay 0 and 5) with the loop in the kernel (``Plant.run``) and,
  timed in the same run, in Python (``Plant.step`` per tick, ``test/tick_loop.py``), and their
  ratio.
"""

import dataclasses
import gc
import math
import os
import statistics
import sys
import time
from typing import Callable, Dict, List, Tuple

from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import CASES, preset, Scenario
from impact_sim_ros.model.simulation import simulate
import numpy as np
import scipy_baseline

TEST_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'test')
DURATION = 20.0
REPEATS = 5
TICK_RATE = 1000.0
TICK_REPEATS = 3
# Repeats slower than this many times the fastest one are reported on stderr.
SPREAD_WARNING = 2.0
REFERENCE_TOLERANCES = (1e-13, 1e-16)
# The call leaves atol at solve_ivp's default (1e-6); 1e-12 is a fair accurate setting.
BASELINES = {
    'baseline_atol_default': (1e-10, None),
    'baseline_atol_1e-12': (1e-10, 1e-12),
}
# The loop delays [ticks] of the sampled sweep point's figures.
SAMPLED_DELAYS = (0, 5)
# Case 5 is in permanent contact well before this (MODEL.md: within about 1-2 s).
CONTACT_TICKS_FROM = 2.0
# Our tolerances, loosest first, for the comparison at equal accuracy: the loosest whose final
# error is at most the baseline's is timed against it (a work-precision comparison).
LADDER = tuple((rtol, rtol * 1e-3) for rtol in np.logspace(-5.0, -11.0, 13))


# The fastest repeat of the timed calls by label: the one other jobs disturbed least.
FASTEST: Dict[str, float] = {}


def _median_time(label: str, function: Callable[[], object],
                 repeats: int = REPEATS) -> Tuple[float, object]:
    """
    Median wall time of ``repeats`` calls after one warm-up call, and the last result.

    As ``timeit`` does, the garbage collector runs once before and is off during the calls:
    a collection triggered by one run's garbage would be billed to the next, and a full
    collection before each call walks every object of the process and leaves the caches cold
    (it doubled a 0.6 ms run). ``_cold_median_time`` measures that case.
    The fastest of them goes to ``FASTEST[label]``.
    """
    result = function()
    times = []
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            start = time.perf_counter()
            result = function()
            times.append(time.perf_counter() - start)
    finally:
        gc.enable()
    FASTEST[label] = min(times)
    if max(times) > SPREAD_WARNING * min(times):
        # Other jobs on this shared machine can stall a run: say so rather than hide it.
        print(f'warning: wall times spread {min(times):.4f} .. {max(times):.4f} s '
              f'({label})', file=sys.stderr)
    return statistics.median(times), result


def _cold_median_time(function: Callable[[], object], repeats: int = REPEATS) -> float:
    """Median wall time of ``repeats`` calls, each right after a full garbage collection."""
    times = []
    for _ in range(repeats):
        gc.collect()
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _error(state, reference) -> float:
    return float(np.max(np.abs(np.asarray(state) - np.asarray(reference))))


def _drift(V: np.ndarray) -> float:
    return float(np.max(np.abs(V / V[0] - 1.0)))


def _case_figures(case: int) -> Dict[str, float]:
    scenario = preset(case)
    key = f'offline.case{case}.'
    figures: Dict[str, float] = {}
    drift = case == 1

    rtol, atol = REFERENCE_TOLERANCES
    start = time.perf_counter()
    reference = scipy_baseline.run(scenario, DURATION, rtol=rtol, atol=atol)
    figures[key + 'time_reference_scipy_s'] = time.perf_counter() - start
    ours_tight = simulate(scenario, DURATION, output_rate=None, rtol=rtol, atol=atol)
    ref = reference.final_state
    scale = max(abs(value) for value in ref)
    figures[key + 'reference_disagreement'] = _error(ours_tight.final_state, ref)
    figures[key + 'reference_events'] = reference.events
    figures[key + 'reference_zero_progress_events'] = reference.zero_progress_events
    figures[key + 'reference_steps'] = reference.steps

    time_ours, ours = _median_time(
        key + 'time_ours_s', lambda: simulate(scenario, DURATION, output_rate=None))
    time_1khz, ours_1khz = _median_time(
        key + 'time_ours_1khz_output_s', lambda: simulate(scenario, DURATION))
    figures[key + 'time_ours_s'] = time_ours
    figures[key + 'time_ours_events_only_ms'] = 1e3 * time_ours
    figures[key + 'time_ours_events_only_fastest_ms'] = 1e3 * FASTEST[key + 'time_ours_s']
    # A run that comes alone, its caches cold (a user's single run): not the target's figure.
    figures[key + 'time_ours_events_only_after_collect_ms'] = 1e3 * _cold_median_time(
        lambda: simulate(scenario, DURATION, output_rate=None))
    figures[key + 'time_ours_1khz_output_s'] = time_1khz
    figures[key + 'final_error_ours'] = _error(ours.final_state, ref)
    figures[key + 'final_rel_error_ours'] = figures[key + 'final_error_ours'] / scale
    figures[key + 'final_error_ours_1khz_output'] = _error(ours_1khz.final_state, ref)
    figures[key + 'ours_contact_steps'] = ours.stats.contact_steps
    figures[key + 'ours_rejected_steps'] = ours.stats.rejected_steps
    figures[key + 'ours_events'] = len(ours.events)
    figures[key + 'ours_output_samples'] = len(ours_1khz.t)
    if drift:
        figures[key + 'V_drift_ours'] = _drift(ours.V)
        figures[key + 'V_drift_ours_tight'] = _drift(ours_tight.V)

    for name, (b_rtol, b_atol) in BASELINES.items():
        elapsed, baseline = _median_time(
            key + f'time_{name}_s',
            lambda: scipy_baseline.run(scenario, DURATION, rtol=b_rtol, atol=b_atol))
        error = _error(baseline.final_state, ref)
        figures[key + f'time_{name}_s'] = elapsed
        figures[key + f'final_error_{name}'] = error
        figures[key + f'final_rel_error_{name}'] = error / scale
        figures[key + f'{name}_steps'] = baseline.steps
        figures[key + f'{name}_nfev'] = baseline.nfev
        figures[key + f'{name}_events'] = baseline.events
        figures[key + f'{name}_zero_progress_events'] = baseline.zero_progress_events
        figures[key + f'speedup_vs_{name}'] = elapsed / time_ours
        figures[key + f'speedup_1khz_output_vs_{name}'] = elapsed / time_1khz
        figures[key + f'accuracy_at_least_{name}'] = int(figures[key + 'final_error_ours']
                                                         <= error)
        matched = _at_equal_accuracy(scenario, ref, error)
        if matched is not None:
            m_rtol, m_time, m_error = matched
            figures[key + f'equal_accuracy_rtol_vs_{name}'] = m_rtol
            figures[key + f'equal_accuracy_error_ours_vs_{name}'] = m_error
            figures[key + f'speedup_at_equal_accuracy_vs_{name}'] = elapsed / m_time
        if drift:
            # Outside the timed runs: V at the steps costs a pass of its own.
            with_v = scipy_baseline.run(scenario, DURATION, rtol=b_rtol, atol=b_atol,
                                        with_lyapunov=True)
            figures[key + f'V_drift_{name}'] = _drift(with_v.V)
    return figures


def _at_equal_accuracy(scenario: Scenario, reference, error: float):
    """
    Time our loosest ladder tolerance whose final error is at most ``error``.

    Returns (rtol, median time, our error), or None if no rung is that accurate.
    """
    for rtol, atol in LADDER:
        result = simulate(scenario, DURATION, output_rate=None, rtol=rtol, atol=atol)
        ours = _error(result.final_state, reference)
        if ours <= error:
            elapsed, _ = _median_time(
                f'{scenario.name} rtol={rtol:g}',
                lambda: simulate(scenario, DURATION, output_rate=None, rtol=rtol, atol=atol))
            return rtol, elapsed, ours
    return None


def _ticks(scenario: Scenario, duration: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Run sampled control tick by tick, timing each tick's plant update alone.

    Returns the tick start times, the cost of each tick [us] and whether the integrator was in
    contact at any point of it (at its start, at its end, or across an event inside it).
    """
    gains = scenario.gains
    plant = Plant(scenario.plant, scenario.initial, TICK_RATE)
    ticks = int(round(duration * TICK_RATE))
    starts = np.arange(ticks) / TICK_RATE
    costs = np.empty(ticks)
    touched = np.empty(ticks, dtype=bool)
    clock = time.perf_counter_ns
    integrator = plant.integrator
    for k in range(ticks):
        # The controller's side, which the plant node does not run: outside the timing.
        force = control_force(plant.state[0], plant.state[1], plant.fw, gains)
        was_in_contact = plant.contact
        events_before = integrator.stats.events
        begin = clock()
        plant.step(force)
        costs[k] = clock() - begin
        touched[k] = was_in_contact or plant.contact or integrator.stats.events != events_before
    return starts, costs * 1e-3, touched


def _free_flight_scenario() -> Scenario:
    # A set-point 0.2 m short of the wall and a start 0.1 m beyond it: the damped oscillation
    # about xd never reaches the wall, so every tick is free flight.
    base = preset(3)
    return dataclasses.replace(
        base, gains=dataclasses.replace(base.gains, xd=-0.2),
        initial=dataclasses.replace(base.initial, x1=-0.3), name='free_flight')


def _tick_figures() -> Dict[str, float]:
    figures: Dict[str, float] = {}
    _ticks(preset(3), 0.5)  # warm-up
    runs: Dict[str, List[Tuple[float, float, int]]] = {}

    def record(name: str, costs: np.ndarray) -> None:
        runs.setdefault(name, []).append(
            (float(np.mean(costs)) if costs.size else math.nan,
             float(np.percentile(costs, 99)) if costs.size else math.nan, int(costs.size)))

    for _ in range(TICK_REPEATS):
        gc.collect()
        _, costs, touched = _ticks(_free_flight_scenario(), DURATION)
        if touched.any():
            raise RuntimeError('the free-flight scenario touched the wall')
        record('free_flight', costs)

        gc.collect()
        starts, costs, touched = _ticks(preset(5), DURATION)
        late = starts >= CONTACT_TICKS_FROM
        if not touched[late].all():
            raise RuntimeError(f'case 5 is not in permanent contact after {CONTACT_TICKS_FROM} s')
        record('contact', costs[late])

        gc.collect()
        _, costs, touched = _ticks(preset(3), DURATION)
        record('free_flight_case3', costs[~touched])
        record('contact_case3', costs[touched])

    for name, values in runs.items():
        figures[f'offline.tick_us_{name}'] = statistics.median(v[0] for v in values)
        figures[f'offline.tick_p99_us_{name}'] = statistics.median(v[1] for v in values)
        figures[f'offline.tick_count_{name}'] = values[0][2]
    return figures


def run() -> Dict[str, float]:
    """Measure every figure of this benchmark; one call takes about half a minute."""
    figures: Dict[str, float] = {}
    for case in CASES:
        figures.update(_case_figures(case))
    for name in BASELINES:
        figures[f'offline.min_speedup_vs_{name}'] = min(
            figures[f'offline.case{case}.speedup_vs_{name}'] for case in CASES)
        figures[f'offline.min_speedup_1khz_output_vs_{name}'] = min(
            figures[f'offline.case{case}.speedup_1khz_output_vs_{name}'] for case in CASES)
        equal = [figures.get(f'offline.case{case}.speedup_at_equal_accuracy_vs_{name}', 0.0)
                 for case in CASES]
        figures[f'offline.min_speedup_at_equal_accuracy_vs_{name}'] = min(equal)
        figures[f'offline.median_speedup_at_equal_accuracy_vs_{name}'] = statistics.median(equal)
        figures[f'offline.accuracy_at_least_{name}_all_cases'] = int(all(
            figures[f'offline.case{case}.accuracy_at_least_{name}'] for case in CASES))
    figures['offline.max_time_ours_events_only_ms'] = max(
        figures[f'offline.case{case}.time_ours_events_only_ms'] for case in CASES)
    figures['offline.max_reference_disagreement'] = max(
        figures[f'offline.case{case}.reference_disagreement'] for case in CASES)
    figures.update(_tick_figures())

    scenario = preset(3)
    elapsed, _ = _median_time(
        'offline.sampled_case3_1khz_s',
        lambda: simulate(scenario, DURATION, control='sampled', sample_rate=TICK_RATE),
        repeats=3)
    figures['offline.sampled_case3_1khz_s'] = elapsed
    figures.update(_sampled_point_figures())
    return figures


def _python_loop():
    """Return the test helper ``tick_loop.python_loop``: the sampled loop of ``Plant.step``."""
    if TEST_DIR not in sys.path:
        sys.path.insert(0, TEST_DIR)
    import tick_loop
    return tick_loop.python_loop


def _sampled_point_figures() -> Dict[str, float]:
    """
    Time a sweep's sampled point with the loop in the kernel and in Python (``Plant.step``).

    Case 3, 20 s at 1 kHz with the output at the ticks (what ``sweeps.points`` simulates), at
    each delay of ``SAMPLED_DELAYS``; both loops timed here, back to back.
    """
    figures: Dict[str, float] = {}
    scenario = preset(3)
    for delay in SAMPLED_DELAYS:
        def point():
            return simulate(scenario, DURATION, control='sampled', sample_rate=TICK_RATE,
                            output_rate=TICK_RATE, delay=delay)

        key = f'offline.sampled_point_delay{delay}_'
        compiled, _ = _median_time(key + 'ms', point)
        with _python_loop()():
            python, _ = _median_time(key + 'python_loop_ms', point, repeats=3)
        figures[key + 'ms'] = 1e3 * compiled
        figures[key + 'fastest_ms'] = 1e3 * FASTEST[key + 'ms']
        figures[key + 'python_loop_ms'] = 1e3 * python
        figures[key + 'speedup_vs_python_loop'] = python / compiled
    return figures


if __name__ == '__main__':
    for name, value in sorted(run().items()):
        print(f'{name} = {value!r}')
