"""The progress line of a long command on stderr."""

import sys
import time
from typing import Optional

TTY_PROGRESS_PERIOD = 0.2
LOG_PROGRESS_PERIOD = 1.0


class ProgressLine:
    """
    A progress line on ``stream`` (stderr): redrawn on a terminal, a line per second otherwise.

    A command calls ``due`` and, when it returns the time, ``rate`` and ``show``; ``end``
    closes a redrawn line.
    """

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.period = TTY_PROGRESS_PERIOD if self.tty else LOG_PROGRESS_PERIOD
        self.next_at = time.monotonic() + self.period
        self.window = (time.monotonic(), 0)
        self.drawn = False

    def due(self, force: bool = False) -> Optional[float]:
        """Return the time if the period has passed (or ``force``), else None."""
        now = time.monotonic()
        if not force and now < self.next_at:
            return None
        self.next_at = now + self.period
        return now

    def rate(self, now: float, count: int) -> float:
        """Return the items per second since the last call, ``count`` items in all at ``now``."""
        start, before = self.window
        self.window = (now, count)
        return (count - before) / max(now - start, 1e-9)

    def show(self, text: str) -> None:
        """Redraw the line with ``text`` on a terminal, else write it as a line."""
        if self.tty:
            self.stream.write('\r\x1b[K' + text)
            self.drawn = True
        else:
            self.stream.write(text + '\n')
        self.stream.flush()

    def end(self) -> None:
        """End the redrawn line, if any."""
        if self.drawn:
            self.stream.write('\n')
            self.stream.flush()
            self.drawn = False
