"""
SIGINT and SIGTERM in a process that supervises others.

They become a stop request that the wait loops poll, not an exception.
"""

import signal
from typing import List, Optional


class Signals:
    """SIGINT and SIGTERM, turned into a flag the loops poll (and restored afterwards)."""

    def __init__(self):
        self.received: List[int] = []
        self.previous = {}

    def __enter__(self):
        for number in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[number] = signal.signal(number, self._handle)
            except ValueError:
                # Not the main thread: signals stay as they were.
                pass
        return self

    def _handle(self, number, frame):
        self.received.append(number)

    def __exit__(self, *exc_info):
        for number, handler in self.previous.items():
            signal.signal(number, handler)
        return False

    @property
    def first(self) -> Optional[int]:
        """Return the first signal received, or None."""
        return self.received[0] if self.received else None
