"""
The compiled integrator kernel: its generated stepper, its pure-Python path and its cache.

The pure-Python path is the same source run with ``NUMBA_DISABLE_JIT=1`` (in a subprocess: the
switch is read once, at numba's import). Both paths do IEEE double arithmetic operation by
operation (numba without fastmath neither reorders nor fuses), and call the same libm for
``pow`` and the same correctly rounded ``sqrt``, so they agree to the bit.
"""

import json
import math
import os
import shutil
import subprocess
import sys

import impact_sim_ros
from impact_sim_ros.model.control import control_force
from impact_sim_ros.model.dynamics import contact_force_at
from impact_sim_ros.model.integrate import contact_stepper
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.integrator import (
    continuous_constants, Integrator, sampled_constants)
from impact_sim_ros.model.params import ControllerGains, PlantParams
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset
import numpy as np
import pytest

PACKAGE_ROOT = os.path.dirname(os.path.abspath(impact_sim_ros.__file__))

# Case 3 through several contacts: continuous control with the 1 kHz output and the trace,
# and sampled ticks through the first contact; printed as exact float reprs.
RUN_CASE = r"""
import json
import numpy as np
from impact_sim_ros.model.integrate.dense_output import OutputSink
from impact_sim_ros.model.integrate.integrator import continuous_constants, Integrator
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.model.scenario import preset


def run():
    scenario = preset(3)
    constants = continuous_constants(scenario.plant, scenario.gains)
    sink = OutputSink(np.arange(1, 1501) / 1e3)
    events, trace = [], []
    integrator = Integrator()
    state, contact = integrator.advance(scenario.initial.as_tuple(), False, 0.0, 1.5,
                                        constants, sink=sink, events=events, trace=trace)
    plant = Plant(scenario.plant, scenario.initial, 1000.0)
    ticks = [plant.step(0.5 - 10.0 * plant.state[0]) for _ in range(200)]
    # The sampled loop in one kernel call: the law with Kf and xd, a delay, through a contact.
    loop = Plant(scenario.plant, scenario.initial, 1000.0)
    loop_events = []
    forces, laws = loop.run(scenario.gains.replace(Kf=0.5, xd=0.01), 500, delay=3,
                            events=loop_events)
    return {'state': state, 'contact': contact,
            'events': [(e.t, e.entering, e.cause, e.state) for e in events],
            'samples': sink.states.tolist(), 'trace': np.vstack(trace).tolist(),
            'ticks': ticks, 'stats': list(vars(integrator.stats).values()),
            'loop': [loop.state, forces.tolist(), laws.tolist(),
                     [(e.t, e.entering, e.cause, e.state) for e in loop_events],
                     list(vars(loop.integrator.stats).values())]}


if __name__ == '__main__':
    print(json.dumps(run()))
"""


def _run(tmp_path, env_changes, script=RUN_CASE):
    path = tmp_path / 'run_case.py'
    path.write_text(script)
    env = dict(os.environ, **env_changes)
    result = subprocess.run([sys.executable, str(path)], env=env, capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr
    return result


def _in_process():
    namespace = {}
    exec(compile(RUN_CASE, 'run_case', 'exec'), namespace)  # noqa: S102 - the constant above
    return json.loads(json.dumps(namespace['run']()))


def test_the_generated_stepper_is_up_to_date():
    with open(contact_stepper.GENERATED_MODULE, encoding='utf-8') as stream:
        stored = stream.read()
    assert stored == contact_stepper.generated_source(), (
        'dop853.py differs from its generator: run '
        '`python -m impact_sim_ros.model.integrate.contact_stepper`')


def test_the_kernel_is_compiled_here():
    from impact_sim_ros.model.integrate.integrator import advance_kernel
    assert hasattr(advance_kernel, 'signatures'), 'NUMBA_DISABLE_JIT is set for the tests'


def test_the_pure_python_path_agrees_bit_for_bit(tmp_path):
    result = _run(tmp_path, {'NUMBA_DISABLE_JIT': '1'})
    pure = json.loads(result.stdout.strip().splitlines()[-1])
    compiled = _in_process()
    assert len(compiled['events']) >= 4 and len(compiled['loop'][3]) >= 2
    assert pure['events'] == compiled['events']
    assert pure == compiled


def test_the_kernels_law_is_control_force_to_the_bit():
    # The law (3) and the contact force that the kernel's sampled loop evaluates at a tick's
    # state (a loop of no ticks: only the law at its start) against the controller's Python.
    rng = np.random.default_rng(1992)
    integrator = Integrator()
    forces, laws = np.empty(1), np.empty(1)
    compiled, python, cut = [], [], 0
    for _ in range(2000):
        p = 0.0 if rng.integers(4) == 0 else rng.uniform(0.0, 2.0)
        plant = PlantParams(m1=1.0, k1=10.0, c1=0.2, m2=10.0, k2=300.0, c2=0.5,
                            H=10.0 ** rng.uniform(3.0, 8.0), p=p)
        gains = ControllerGains(Kp=rng.uniform(0.0, 50.0), Kv=rng.uniform(-1.0, 5.0),
                                Kf=rng.uniform(0.0, 3.0), xd=rng.uniform(-0.1, 0.3))
        x = (rng.uniform(-1e-2, 1e-2), rng.uniform(-3.0, 3.0), rng.uniform(-1e-2, 1e-2),
             rng.uniform(-3.0, 3.0))
        contact = bool(rng.integers(2))
        integrator.advance_ticks(x, contact, sampled_constants(plant, 0.0), gains, 1000.0, 0,
                                 math.inf, 0, forces, laws)
        compiled.append(laws[0])
        fw = contact_force_at(x, plant, contact)
        python.append(control_force(x[0], x[1], fw, gains))
        cut += contact and x[0] > x[2] and 1.0 + plant.p * (x[1] - x[3]) < 0.0
    assert cut > 50  # contact states whose force the law (4) cuts at 0
    compiled, python = np.array(compiled), np.array(python)
    np.testing.assert_array_equal(compiled, python)
    np.testing.assert_array_equal(compiled.view(np.int64), python.view(np.int64))


def test_the_pure_python_path_has_readable_tracebacks(tmp_path):
    # Without the compiler a failure inside the kernel shows the kernel's own lines.
    path = tmp_path / 'failing.py'
    path.write_text(RUN_CASE.replace('def run():', 'integrator_module.transition = None\n\n\n'
                                     'def run():').replace(
        'import json', 'import json\nimport impact_sim_ros.model.integrate.integrator as '
        'integrator_module'))
    env = dict(os.environ, NUMBA_DISABLE_JIT='1')
    result = subprocess.run([sys.executable, str(path)], env=env, capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode != 0
    assert 'integrate/integrator.py' in result.stderr and 'in _free' in result.stderr
    assert "'NoneType' object is not callable" in result.stderr


def _read_only_copy(tmp_path):
    """
    Copy the package to ``tmp_path``/site without its caches, where none can be written.

    A file where ``__pycache__`` would be stops any writer there, root included (a test run as
    root writes to read-only directories).
    """
    site = tmp_path / 'site'
    shutil.copytree(PACKAGE_ROOT, site / 'impact_sim_ros',
                    ignore=shutil.ignore_patterns('__pycache__'))
    (site / 'impact_sim_ros' / 'model' / 'integrate' / '__pycache__').write_text('')
    return site


READ_ONLY_RUN = r"""
import warnings
warnings.simplefilter('always')
import impact_sim_ros.model.integrate.jit as jit
from impact_sim_ros.model.integrate.events import in_contact
assert jit.__file__.startswith({site!r}), jit.__file__
print('cache', jit.CACHE, in_contact((1e-3, 0.0, 0.0, 0.0), 0.1))
"""


@pytest.mark.parametrize('user_cache_writable', [True, False])
def test_a_read_only_install_runs_with_one_warning(tmp_path, user_cache_writable):
    site = _read_only_copy(tmp_path)
    cache = tmp_path / 'user-cache'
    if user_cache_writable:
        cache.mkdir()
    else:
        cache.write_text('')  # a file: no directory can be made below it
        cache = cache / 'below'
    script = READ_ONLY_RUN.format(site=str(site))
    env = {'PYTHONPATH': str(site), 'XDG_CACHE_HOME': str(cache), 'NUMBA_CACHE_DIR': ''}
    result = _run(tmp_path, env, script)
    assert result.stderr.count('KernelCacheWarning') == 1, result.stderr
    assert result.stdout.strip() == f'cache {user_cache_writable} True'


def test_the_kernel_loads_from_the_cache_in_a_new_process(tmp_path):
    # make venv warmed the cache: a new process must not compile (seconds), only load.
    script = ('import time\nstart = time.perf_counter()\n'
              'from impact_sim_ros.model.integrate.warm import warm\nwarm()\n'
              'print(time.perf_counter() - start)\n')
    seconds = float(_run(tmp_path, {}, script).stdout.strip().splitlines()[-1])
    assert seconds < 10.0, f'{seconds:.1f} s: the kernel was compiled, not loaded'


def test_a_sink_and_events_fill_in_place():
    scenario = preset(3)
    sink = OutputSink(np.linspace(0.01, 1.0, 100))
    events = []
    Integrator().advance(scenario.initial.as_tuple(), False, 0.0, 1.0,
                         continuous_constants(scenario.plant, scenario.gains), sink=sink,
                         events=events)
    assert sink.filled == 100 and events
    assert np.all(np.isfinite(sink.states))
    assert sink.contact.any() and not sink.contact.all()


def test_a_tick_after_a_failed_tick_starts_from_the_kept_state():
    # The integrator does not rewrite a state it returned itself: a failed tick must not
    # leave its partial progress behind for the next one.
    scenario = preset(3)
    plant = Plant(scenario.plant, scenario.initial, 1000.0)
    while not plant.contact:
        plant.step(1.0)
    plant.step(1.0)
    plant.integrator.max_steps = 2
    with pytest.raises(ValueError, match='more than 2 steps'):
        for _ in range(100):
            before, tick, contact = plant.state, plant.tick, plant.contact
            plant.step(1.0)
    assert (plant.state, plant.tick) == (before, tick)
    plant.integrator.max_steps = 1000
    after = plant.step(1.0)
    fresh = Plant(scenario.plant, scenario.initial, 1000.0)
    fresh.state, fresh.contact, fresh.tick = before, contact, tick
    np.testing.assert_allclose(after, fresh.step(1.0), rtol=1e-9, atol=1e-12)


def test_importing_the_model_does_not_import_numba(tmp_path):
    # Only a process that integrates pays for numba's import (about a second).
    script = ('import sys\nimport impact_sim_ros.cli.main\n'
              'import impact_sim_ros.model.simulation\nimport impact_sim_ros.analysis\n'
              'print("numba" in sys.modules)\n')
    assert _run(tmp_path, {}, script).stdout.strip() == 'False'
