"""
SIGINT and SIGTERM as a stop request: the one way this package handles them.

``StopSignals`` notes each signal (its number, and the time of the first) for the loops that
poll it (``impact-sim run``, the recorder); given ``raise_as``, the handler also raises that
exception at the first signal (``impact-sim replay``) or at every one (``impact-sim sweep``),
except inside ``deferred()``, where the raise waits until the block ends. ``ignore()`` is the
last step of a process whose work is done: a signal then has nothing left to stop. ROS-free.
"""

from contextlib import contextmanager
import signal
import threading
import time
from typing import Callable, Dict, Iterator, List, Optional

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """
    SIGINT and SIGTERM, noted as a stop request while installed.

    Parameters
    ----------
    raise_as : callable, optional
        ``signal number -> exception`` raised from the handler; None: only noted.
    every : bool
        Raise at every signal, not only at the first.

    Attributes
    ----------
    received : list of int
        The signal numbers in arrival order.
    first_ns : int
        ``time.time_ns()`` when the first came (0 before).

    """

    def __init__(self, raise_as: Optional[Callable[[int], BaseException]] = None,
                 every: bool = False):
        self.raise_as = raise_as
        self.every = every
        self.received: List[int] = []
        self.first_ns = 0
        self.previous: Dict[int, object] = {}
        self.critical = False
        self.pending: Optional[int] = None

    def install(self) -> 'StopSignals':
        """Put the handler in place (main thread only: elsewhere signals stay as they are)."""
        if threading.current_thread() is threading.main_thread():
            for number in STOP_SIGNALS:
                self.previous[number] = signal.signal(number, self._handle)
        return self

    def restore(self) -> None:
        """Put back the handlers that were in place before ``install``."""
        for number, handler in self.previous.items():
            signal.signal(number, handler)
        self.previous.clear()

    def __enter__(self) -> 'StopSignals':
        return self.install()

    def __exit__(self, *exc_info) -> bool:
        self.restore()
        return False

    def _handle(self, number, frame) -> None:
        if not self.received:
            self.first_ns = time.time_ns()
        self.received.append(number)
        if self.raise_as is None or (len(self.received) > 1 and not self.every):
            return
        if self.critical:
            self.pending = number
        else:
            raise self.raise_as(number)

    @property
    def first(self) -> Optional[int]:
        """Return the first signal received, or None."""
        return self.received[0] if self.received else None

    @property
    def requested(self) -> bool:
        """Tell whether a stop signal came."""
        return bool(self.received)

    @property
    def urgent(self) -> bool:
        """Tell whether a second signal came: no more waiting."""
        return len(self.received) > 1

    @contextmanager
    def deferred(self) -> Iterator[None]:
        """Raise nothing inside the block; a signal that came in it is raised at its end."""
        self.critical = True
        try:
            yield
        finally:
            self.critical = False
        if self.pending is not None:
            number, self.pending = self.pending, None
            raise self.raise_as(number)


def ignore() -> None:
    """
    Ignore SIGINT and SIGTERM from now on (main thread only).

    For the end of a process whose work is done: the interpreter's teardown puts back the
    default action for a signal with a Python handler (not for one that is ignored), so a
    late signal would end the process by the signal, after a clean stop.
    """
    if threading.current_thread() is threading.main_thread():
        for number in STOP_SIGNALS:
            signal.signal(number, signal.SIG_IGN)
