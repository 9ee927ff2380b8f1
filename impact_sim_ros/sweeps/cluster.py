"""
The Dask client of a sweep: a ``LocalCluster`` started and stopped here, or an existing one.

``connect(workers=N)`` starts a ``LocalCluster`` of N worker processes with one thread each on
the loopback interface, without the dashboard (no port to clash with another sweep), and
closes it when the ``with`` block ends, however it ends. ``connect(scheduler=ADDRESS)``
connects to the scheduler of an existing cluster, of any number of machines, and only
disconnects at the end: a cluster this process did not start is never closed. Its workers must
be able to import ``impact_sim_ros`` (the same version, as the tasks are this package's
functions).

The local workers are spawned with SIGINT ignored: Ctrl-C in a terminal signals the whole
foreground process group, and it is this process that stops the sweep and closes the cluster;
workers dying of KeyboardInterrupt on their own would only print tracebacks. Dask's log
messages below ERROR (start-up, shutdown, worker restarts) are not shown. The local cluster
runs with ``LOCAL_CONFIG``; an existing cluster keeps its own configuration.
"""

from contextlib import contextmanager
from dataclasses import dataclass
import logging
import os
import signal
import threading
from typing import Iterator, Optional

from impact_sim_ros.errors import ClusterError, one_line, ParameterError

CONNECT_TIMEOUT = 10.0
WORKER_TIMEOUT = 30.0
CLOSE_TIMEOUT = 20.0
_LOGGERS = ('distributed', 'tornado', 'asyncio', 'bokeh')
# For the local cluster only (its nannies hand the configuration to the worker processes they
# spawn, restarts included), three of Dask's defaults that cost a point's computation time:
# - the statistical profiler samples the task thread's stack every 10 ms for a dashboard
#   nobody sees;
# - the event loops tick every 20 ms;
# - MALLOC_TRIM_THRESHOLD_=65536 in the workers' environment makes glibc hand freed memory
#   back to the system at once; a point allocates and frees hundreds of 160 kB arrays (20001
#   samples), which then fault in again page by page: in a worker thread that doubled the
#   system time (glibc's own defaults still trim and map such arrays: the point loop raises
#   its thresholds, ``points.keep_memory``, in any process). The thread limits of Dask's
#   pre-spawn environment are kept.
LOCAL_CONFIG = {
    'distributed.worker.profile.enabled': False,
    'distributed.admin.tick.interval': '1s',
    'distributed.nanny.pre-spawn-environ': {
        'OMP_NUM_THREADS': 1, 'MKL_NUM_THREADS': 1, 'OPENBLAS_NUM_THREADS': 1},
}


@dataclass
class Connection:
    """
    A client and what the sweep needs to know about its cluster.

    Attributes
    ----------
    client : distributed.Client
        The client tasks are submitted through.
    threads : int
        Worker threads when connected (the batches kept in flight scale with it).
    description : str
        E.g. ``'local cluster, 2 workers'`` or ``'scheduler tcp://10.0.0.5:8786, 16 threads'``.
    owned : bool
        Whether the cluster was started here (and is closed at the end).

    """

    client: object
    threads: int
    description: str
    owned: bool


def default_workers() -> int:
    """Return the number of cores this process may run on (one local worker per core)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


@contextmanager
def _quiet_logs() -> Iterator[None]:
    loggers = [logging.getLogger(name) for name in _LOGGERS]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


@contextmanager
def _ignored(*numbers: int) -> Iterator[None]:
    """Ignore the signals ``numbers`` in this process for the block (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {number: signal.signal(number, signal.SIG_IGN) for number in numbers}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _threads(client) -> int:
    workers = client.scheduler_info().get('workers', {})
    return sum(int(worker.get('nthreads', 1)) for worker in workers.values())


def _start_local(workers: int):
    import dask
    from distributed import Client, LocalCluster
    try:
        # Spawned while SIGINT is ignored, the worker processes inherit SIG_IGN for it.
        with _ignored(signal.SIGINT), dask.config.set(LOCAL_CONFIG):
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host='127.0.0.1',
                dashboard_address=None, silence_logs=logging.ERROR,
                # No dashboard; the scheduler's HTTP server (health routes) it always starts
                # goes to a free loopback port instead of 8787, which another may hold.
                scheduler_kwargs={'dashboard_address': '127.0.0.1:0'})
    except Exception as error:  # noqa: B902 - whatever stops the start-up is one line
        raise ClusterError(f'cannot start a local Dask cluster of {workers} worker(s): '
                           f'{type(error).__name__}: {error}') from None
    try:
        client = Client(cluster, set_as_default=False)
    except BaseException:
        cluster.close(timeout=CLOSE_TIMEOUT)
        raise
    return cluster, client


def _connect_remote(address: str):
    from distributed import Client
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except Exception as error:  # noqa: B902 - a bad address or a dead scheduler is one line
        reason = one_line(error) or type(error).__name__
        raise ClusterError(f'cannot connect to the Dask scheduler {address}: {reason}') from None
    try:
        client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
    except Exception:  # noqa: B902 - dask raises TimeoutError or OSError here
        client.close()
        raise ClusterError(f'the Dask scheduler {address} has no worker (waited '
                           f'{WORKER_TIMEOUT:g} s)') from None
    return client


@contextmanager
def connect(workers: Optional[int] = None, scheduler: Optional[str] = None
            ) -> Iterator[Connection]:
    """
    Yield a ``Connection`` to a new local cluster or to the scheduler at ``scheduler``.

    Parameters
    ----------
    workers : int, optional
        Worker processes of the local cluster (default ``default_workers()``); not with
        ``scheduler``.
    scheduler : str, optional
        Address of an existing scheduler, e.g. ``tcp://host:8786``.

    Raises
    ------
    ClusterError
        If the cluster cannot be started or reached.

    """
    if workers is not None and scheduler is not None:
        raise ParameterError('give workers or scheduler, not both')
    with _quiet_logs():
        if scheduler is None:
            count = default_workers() if workers is None else workers
            if count < 1:
                raise ParameterError(f'workers = {count!r} must be >= 1')
            cluster, client = _start_local(count)
            connection = Connection(client=client, threads=_threads(client) or count,
                                    description=f'local cluster, {count} worker(s)',
                                    owned=True)
        else:
            cluster, client = None, _connect_remote(scheduler)
            threads = _threads(client)
            connection = Connection(client=client, threads=max(threads, 1),
                                    description=f'scheduler {scheduler}, {threads} thread(s)',
                                    owned=False)
        try:
            yield connection
        finally:
            # Closing must not be cut short by a second Ctrl-C: it stops the workers.
            with _ignored(signal.SIGINT, signal.SIGTERM):
                client.close(timeout=CLOSE_TIMEOUT)
                if cluster is not None:
                    cluster.close(timeout=CLOSE_TIMEOUT)
