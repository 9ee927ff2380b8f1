"""The plant loop's counters and timer periods, per diagnostics report and for the whole run."""

import bisect
import collections
import itertools
import math
import time
from typing import Optional

# The run's timer-period histogram (RunPeriods): 1 % wide bins from 1 us to about 22 s.
PERIOD_BIN_MIN_S = 1e-6
PERIOD_BIN_RATIO = 1.01
PERIOD_BINS = 1700
_LOG_BIN_RATIO = math.log(PERIOD_BIN_RATIO)


class RunPeriods:
    """
    Every timer period of the run in logarithmic bins, for quantiles over the whole run.

    Bin 0 holds periods up to ``PERIOD_BIN_MIN_S``, bin i > 0 those up to
    ``PERIOD_BIN_MIN_S * PERIOD_BIN_RATIO ** i`` (the last bin also everything longer); a
    quantile is reported as its bin's geometric middle, within 0.5 % of the true period.
    """

    def __init__(self):
        self.counts = [0] * PERIOD_BINS
        self.count = 0
        self.max = 0.0

    def add(self, period: float) -> None:
        index = 0
        if period > PERIOD_BIN_MIN_S:
            index = min(PERIOD_BINS - 1,
                        int(math.log(period / PERIOD_BIN_MIN_S) / _LOG_BIN_RATIO) + 1)
        self.counts[index] += 1
        self.count += 1
        if period > self.max:
            self.max = period

    def quantile(self, q: float) -> float:
        """Return the ``q`` quantile of the periods (the one of rank q * count), 0 if none."""
        if not self.count:
            return 0.0
        rank = min(self.count - 1, int(q * self.count))
        index = bisect.bisect_right(list(itertools.accumulate(self.counts)), rank)
        middle = PERIOD_BIN_MIN_S * PERIOD_BIN_RATIO ** (index - 0.5) if index else 0.0
        return min(middle, self.max)


class WindowPeriods(collections.deque):
    """The timer periods since the last report; once the loop runs, each also goes to ``run``."""

    def __init__(self):
        super().__init__(maxlen=20000)
        self.run = RunPeriods()
        self.counting = False

    def append(self, period: float) -> None:
        super().append(period)
        if self.counting:
            self.run.add(period)


class LoopStatistics:
    """
    Counters and timing of the loop since the last diagnostics report, and of the whole run.

    The run starts at the first advanced tick: from there on ``first_tick_at`` and
    ``last_tick_at`` (``time.monotonic()`` of the first and the latest advanced tick) are kept
    and every timer period also goes into ``periods.run``.
    """

    def __init__(self):
        self.periods = WindowPeriods()
        self.last_callback: Optional[float] = None
        self._ticks = 0
        self.first_tick_at: Optional[float] = None
        self.last_tick_at: Optional[float] = None
        self.late_ticks = 0
        self.stale_commands = 0
        self.no_command_ticks = 0
        self.rejected_commands = 0
        self.ignored_commands = 0
        self.window_ticks = 0
        self.window_start = time.monotonic()

    @property
    def ticks(self) -> int:
        """Return the number of ticks advanced since the start."""
        return self._ticks

    @ticks.setter
    def ticks(self, value: int) -> None:
        now = time.monotonic()
        if self.first_tick_at is None:
            self.first_tick_at = now
            self.periods.counting = True
        self.last_tick_at = now
        self._ticks = value

    @property
    def run_wall_time(self) -> float:
        """Return the steady time from the first advanced tick to the latest one [s]."""
        if self.first_tick_at is None:
            return 0.0
        return self.last_tick_at - self.first_tick_at
