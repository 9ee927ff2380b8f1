"""
Batches of sweep points on a Dask client, handed back in index order.

``BatchRunner(client, spec, threads).batches()`` yields the ``Batch`` es of the whole grid in
index order, whatever order they finish in, so that the table can be streamed to disk as it
grows and comes out the same for any number of workers. Three bounds keep a grid of any size
cheap for the scheduler and for memory:

- a batch is sized to take about ``TARGET_SECONDS`` of a worker's time (the seconds per point
  are measured as batches come back; the first batches hold one point each), at most
  ``MAX_BATCH`` points and at most an even share of what is left per thread, so that the last
  batches keep every worker busy;
- at most ``IN_FLIGHT_PER_THREAD`` batches per worker thread are submitted and not finished,
  enough for a worker never to wait for its next task; but a batch of the end (its size set by
  the share of what is left, not by the target time) is submitted only into a free thread:
  the scheduler hands a task to a worker at once, and one queued behind a long batch on a busy
  worker ran after the others had finished everything (a 400-point grid on 2 workers: the
  second worker idle for a fifth of the sweep);
- at most ``AHEAD_PER_THREAD`` batches per thread are submitted and not yet handed back: a
  slow or retried batch holds back the ones after it only up to that many, so the finished
  rows waiting for their turn stay few.

A worker that dies loses only the batch it was running. The scheduler reschedules it on its
own up to its ``allowed-failures`` (Dask's default 3); a batch that still fails with
``KilledWorker`` (or that was cancelled under us) is submitted again, up to ``MAX_ATTEMPTS``
times in all. Any other exception of a batch is an error of the sweep (``SweepError``): the
point function catches the points' own errors, so what reaches here is a broken worker, e.g.
one that cannot import this package.

Closing the generator (``contextlib.closing``, or an exception in the loop that consumes it,
such as KeyboardInterrupt) cancels every batch still submitted.
"""

import math
from typing import Callable, Dict, Iterator, Optional, Tuple
import uuid

from impact_sim_ros.errors import ParameterError, SweepError
from impact_sim_ros.sweeps.points import Batch, evaluate_batch, SweepSpec

TARGET_SECONDS = 1.0
MAX_BATCH = 1000
IN_FLIGHT_PER_THREAD = 2
AHEAD_PER_THREAD = 8
MAX_ATTEMPTS = 3
# Weight of the newest batch in the running estimate of the seconds per point.
ESTIMATE_WEIGHT = 0.3


class BatchSizer:
    """
    Size the next batch from the measured seconds per point (see the module docstring).

    Parameters
    ----------
    threads : int
        Worker threads.
    batch_size : int, optional
        A fixed size instead (the last batch may be shorter).

    """

    def __init__(self, threads: int, batch_size: Optional[int] = None):
        if batch_size is not None and batch_size < 1:
            raise ParameterError(f'batch_size = {batch_size!r} must be >= 1')
        self.threads = max(int(threads), 1)
        self.fixed = batch_size
        self.seconds_per_point: Optional[float] = None

    def observe(self, batch: Batch) -> None:
        """Update the estimate with a finished batch."""
        per_point = batch.seconds / max(batch.stop - batch.start, 1)
        if self.seconds_per_point is None:
            self.seconds_per_point = per_point
        else:
            self.seconds_per_point += ESTIMATE_WEIGHT * (per_point - self.seconds_per_point)

    def _target(self) -> int:
        """Return the points of ``TARGET_SECONDS`` (1 before any measurement)."""
        if self.seconds_per_point is None:
            return 1
        return int(round(TARGET_SECONDS / max(self.seconds_per_point, 1e-9)))

    def size(self, remaining: int) -> int:
        """Return the size of the next batch when ``remaining`` points are not submitted."""
        if self.fixed is not None:
            return min(self.fixed, remaining)
        share = math.ceil(remaining / self.threads)
        return max(1, min(self._target(), MAX_BATCH, share, remaining))

    def at_the_end(self, remaining: int) -> bool:
        """
        Tell whether the next batch is one of the end: sized by the share, not by the target.

        Such a batch is a large part of what is left; queued behind another batch on a busy
        worker, it would end well after the others.
        """
        if self.fixed is not None:
            return False
        return math.ceil(remaining / self.threads) < min(self._target(), MAX_BATCH)


class BatchRunner:
    """
    Run the batches of ``spec`` on ``client``; iterate ``batches()`` for them in index order.

    Parameters
    ----------
    client : distributed.Client
        Where the batches run.
    spec : SweepSpec
        The sweep.
    threads : int
        Worker threads of the cluster (sizes the bounds).
    batch_size : int, optional
        Fixed batch size instead of the adaptive one.
    function : callable, optional
        ``(spec, start, stop) -> Batch``; default ``points.evaluate_batch``.
    on_finished : callable, optional
        Called with the number of points of each batch that finishes (for a progress bar),
        in the order they finish.

    Attributes
    ----------
    retries : int
        Batches submitted again after a worker died.
    submitted : int
        Batches submitted, retries included.
    compute_seconds : float
        Worker time of the batches handed back.

    """

    def __init__(self, client, spec: SweepSpec, threads: int, *,
                 batch_size: Optional[int] = None,
                 function: Callable[[SweepSpec, int, int], Batch] = evaluate_batch,
                 on_finished: Optional[Callable[[int], None]] = None):
        self.client = client
        self.spec = spec
        self.sizer = BatchSizer(threads, batch_size)
        self.max_in_flight = IN_FLIGHT_PER_THREAD * self.sizer.threads
        self.max_ahead = AHEAD_PER_THREAD * self.sizer.threads
        self.function = function
        self.on_finished = on_finished
        self.retries = 0
        self.submitted = 0
        self.compute_seconds = 0.0
        self._token = uuid.uuid4().hex[:12]
        self._completed = None

    def _submit(self, in_flight: Dict[object, Tuple[int, int, int]], start: int, stop: int,
                attempt: int) -> None:
        key = f'impact-sim-sweep-{self._token}-{start}-{stop}-{attempt}'
        future = self.client.submit(self.function, self.spec, start, stop, key=key)
        in_flight[future] = (start, stop, attempt)
        self._completed.add(future)
        self.submitted += 1

    def _failed(self, future, start: int, stop: int, attempt: int, in_flight) -> None:
        from distributed import KilledWorker
        if future.status == 'cancelled':
            error, lost = 'cancelled by the scheduler', True
        else:
            exception = future.exception()
            error = f'{type(exception).__name__}: {exception}'
            lost = isinstance(exception, KilledWorker)
        if lost and attempt < MAX_ATTEMPTS:
            self.retries += 1
            self._submit(in_flight, start, stop, attempt + 1)
            return
        tries = f' after {attempt} attempt(s)' if lost else ''
        raise SweepError(f'batch of points {start}..{stop - 1} failed{tries}: '
                         f'{" ".join(error.split())}')

    def _in_flight_limit(self, remaining: int) -> int:
        """Return the batches that may be in flight before the next (see the module docstring)."""
        if self.sizer.at_the_end(remaining):
            return self.sizer.threads
        return self.max_in_flight

    def batches(self) -> Iterator[Batch]:
        """Yield every batch of the grid in index order (see the module docstring)."""
        from distributed import as_completed
        total = self.spec.size
        in_flight: Dict[object, Tuple[int, int, int]] = {}
        finished: Dict[int, Batch] = {}
        next_submit = next_yield = 0
        # Not distributed.wait: it needs a default client, and ours is not the default one.
        # The results come with the futures, fetched in the client's loop thread: the main
        # thread then only waits on as_completed's condition. A Ctrl-C inside distributed's
        # sync() (future.result()) before its own future existed made its cancel callback
        # fail with a NameError traceback on stderr.
        self._completed = as_completed(loop=self.client.loop, with_results=True,
                                       raise_errors=False)
        try:
            while next_yield < total:
                while (next_submit < total and len(in_flight) < self._in_flight_limit(
                        total - next_submit) and len(in_flight) + len(finished) < self.max_ahead):
                    stop = next_submit + self.sizer.size(total - next_submit)
                    self._submit(in_flight, next_submit, stop, 1)
                    next_submit = stop
                future, batch = next(self._completed)
                start, stop, attempt = in_flight.pop(future)
                if future.status != 'finished':
                    self._failed(future, start, stop, attempt, in_flight)
                    continue
                self.sizer.observe(batch)
                finished[start] = batch
                if self.on_finished is not None:
                    self.on_finished(stop - start)
                while next_yield in finished:
                    batch = finished.pop(next_yield)
                    self.compute_seconds += batch.seconds
                    next_yield = batch.stop
                    yield batch
        finally:
            if in_flight:
                self.client.cancel(list(in_flight), force=True)


def serial_batches(spec: SweepSpec, batch_size: int = 1,
                   function: Callable[[SweepSpec, int, int], Batch] = evaluate_batch
                   ) -> Iterator[Batch]:
    """Yield the batches of ``spec`` computed one after another in this process (no Dask)."""
    for start in range(0, spec.size, batch_size):
        yield function(spec, start, min(start + batch_size, spec.size))
