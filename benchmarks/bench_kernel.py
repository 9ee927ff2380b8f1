"""
Kernel benchmark: what the compiled integrator costs before its first tick.

``run()`` returns figures named ``kernel.*``, each from a fresh interpreter running
``python -m impact_sim_ros.model.integrate.warm`` (the calls every user of the kernel makes):

- ``kernel.compile_cold_s``: with an empty cache (``NUMBA_CACHE_DIR`` a new directory, so the
  package's own cache is neither read nor touched): numba compiles every function;
- ``kernel.startup_warm_s``: the same calls with the cache that ``make venv`` filled: numba
  loads the machine code; and ``kernel.process_warm_s``, the whole process from its start
  (the interpreter, the imports, the loading) to its exit;
- ``kernel.load_average_*``: the 1-minute load before and after (2 shared cores).
"""

import os
import re
import subprocess
import sys
import tempfile
import time
from typing import Dict

WARM = (sys.executable, '-m', 'impact_sim_ros.model.integrate.warm')
READY = re.compile(r'integrator kernel ready in (?P<seconds>[0-9.]+) s')


def _warm(env: Dict[str, str]) -> float:
    """Run the warm-up in a new process; return the seconds its calls took."""
    result = subprocess.run(WARM, env=env, capture_output=True, text=True, timeout=600,
                            check=True)
    return float(READY.search(result.stdout)['seconds'])


def run() -> Dict[str, float]:
    """Measure the cold compile and the warm start-up (see the docstring)."""
    figures = {'kernel.load_average_before': os.getloadavg()[0]}
    env = {key: value for key, value in os.environ.items() if key != 'NUMBA_DISABLE_JIT'}
    with tempfile.TemporaryDirectory(prefix='bench_kernel_') as cache:
        figures['kernel.compile_cold_s'] = _warm(dict(env, NUMBA_CACHE_DIR=cache))
    env.pop('NUMBA_CACHE_DIR', None)
    _warm(env)  # fills the package's cache if it was not (then the next run loads it)
    start = time.perf_counter()
    figures['kernel.startup_warm_s'] = _warm(env)
    figures['kernel.process_warm_s'] = time.perf_counter() - start
    figures['kernel.load_average_after'] = os.getloadavg()[0]
    return figures


if __name__ == '__main__':
    for name, value in sorted(run().items()):
        print(f'{name} = {value!r}')
