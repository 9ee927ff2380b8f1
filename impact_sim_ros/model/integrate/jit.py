"""
The compiler of the integrator's kernel: numba's ``njit`` with its on-disk cache.

Every compiled function of ``integrate/`` is decorated with ``njit`` from here, so that the
whole kernel is compiled (or not) one way. numba keeps the machine code in ``__pycache__``
next to the source (``cache=True``); ``make venv`` and ``python -m
impact_sim_ros.model.integrate.warm`` fill it, so that a node or ``impact-sim`` loads the
kernel instead of compiling it.

numba checks a cached function against its own source file only, not against the functions
it calls in other files; ``integrate/`` compiles as one unit, so a change to any of its files
clears its cache here (``_clear_stale_cache``) before anything loads from it.

Where that directory is not writable (a read-only install) numba falls back to
``NUMBA_CACHE_DIR`` or the user's cache directory and compiles there once; where no cache
directory is writable at all the kernel is compiled in memory at every start. Either way one
``KernelCacheWarning`` says so. ``NUMBA_DISABLE_JIT=1`` runs the same source as plain Python,
with readable tracebacks.

numba itself is imported at the first call of a kernel function, not at the kernel's import.
"""

import glob
import hashlib
import os
import tempfile
import warnings

# numba's own switch (numba.core.config reads it the same way), read without importing numba.
DISABLE_JIT = os.environ.get('NUMBA_DISABLE_JIT', '0') not in ('', '0')


class KernelCacheWarning(UserWarning):
    """The compiled kernel's cache is not next to its source: it is compiled elsewhere."""


_HERE = os.path.dirname(os.path.abspath(__file__))


def _writable(directory: str) -> bool:
    # numba's own test (its _CacheLocator.ensure_cache_path): create it, write a file in it.
    try:
        os.makedirs(directory, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError:
        return False
    return True


def _sources_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(glob.glob(os.path.join(_HERE, '*.py'))):
        with open(path, 'rb') as stream:
            digest.update(os.path.basename(path).encode() + b'\0' + stream.read())
    return digest.hexdigest()


def _clear_stale_cache(cache: str) -> None:
    """Remove numba's index and data files in ``cache`` if any kernel source has changed."""
    stamp = os.path.join(cache, 'kernel-sources.sha256')
    digest = _sources_digest()
    try:
        with open(stamp, encoding='utf-8') as stream:
            if stream.read() == digest:
                return
    except OSError:
        pass
    for path in glob.glob(os.path.join(cache, '*.nb[ic]')):
        os.remove(path)
    with open(stamp, 'w', encoding='utf-8') as stream:
        stream.write(digest)


def _user_cache_directory() -> str:
    given = os.environ.get('NUMBA_CACHE_DIR')
    if given:
        return given
    # numba's _UserWideCacheLocator: the platform's user cache directory, then numba.
    from numba.misc.appdirs import user_cache_dir
    return user_cache_dir(appname='numba')


def _choose_cache() -> bool:
    """Return whether to cache; warn once when the cache is not beside the source."""
    if DISABLE_JIT or os.environ.get('NUMBA_CACHE_DIR'):
        return True
    in_tree = os.path.join(_HERE, '__pycache__')
    if _writable(in_tree):
        _clear_stale_cache(in_tree)
        return True
    elsewhere = _user_cache_directory()
    if _writable(elsewhere):
        warnings.warn(f'the integrator kernel cannot be cached next to its source in {_HERE} '
                      f'(not writable): it is compiled once into {elsewhere}',
                      KernelCacheWarning, stacklevel=2)
        return True
    warnings.warn(f'the integrator kernel cannot be cached ({_HERE} and {elsewhere} are not '
                  'writable; set NUMBA_CACHE_DIR): it is compiled at every start',
                  KernelCacheWarning, stacklevel=2)
    return False


CACHE = _choose_cache()
# The functions decorated before the first call of any of them; None once numba has them.
_DEFERRED = []
_DISPATCHERS = {}


class _Deferred:
    """
    A kernel function until the first call of any kernel function: then numba's dispatcher.

    numba's import costs a process about a second; the many that import the model without
    integrating anything (the controller, the analysis, ``impact-sim --help``) skip it.
    """

    def __init__(self, function):
        self.py_func = function
        self.__name__ = function.__name__
        self.__qualname__ = function.__qualname__
        self.__module__ = function.__module__
        self.__doc__ = function.__doc__
        self.__wrapped__ = function

    def __call__(self, *args):
        return _compiled(self)(*args)

    def __getattr__(self, name):
        return getattr(_compiled(self), name)


def _compiled(deferred: _Deferred):
    if _DEFERRED:
        _dispatch_all()
    return _DISPATCHERS[deferred]


def _dispatch_all() -> None:
    """Hand every deferred function to numba; rebind the package's names of them."""
    import sys
    for deferred in _DEFERRED:
        _DISPATCHERS[deferred] = _numba_njit(deferred.py_func)
    _DEFERRED.clear()
    # A compiled caller finds its callees by the names in its module: they must name the
    # dispatchers, not these stand-ins.
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith('impact_sim_ros.'):
            continue
        namespace = vars(module)
        for key, value in list(namespace.items()):
            if isinstance(value, _Deferred):
                namespace[key] = _DISPATCHERS[value]


def _numba_njit(function):
    import numba
    return numba.njit(cache=CACHE, nogil=True)(function)


def njit(function):
    """Compile ``function`` in nopython mode with IEEE semantics (no fastmath), cached."""
    if DISABLE_JIT:
        return function
    if _DISPATCHERS and not _DEFERRED:
        return _numba_njit(function)  # defined after the first call of the kernel
    deferred = _Deferred(function)
    _DEFERRED.append(deferred)
    return deferred
