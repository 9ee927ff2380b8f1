"""The plant loop's counters and timer periods, per diagnostics report and for the whole run."""

import bisect
import collections
import itertools
import math
import time
from typing import Dict, Optional, Tuple

# The run's timer-period histogram (RunPeriods): 1 % wide bins from 1 us to about 22 s.
PERIOD_BIN_MIN_S = 1e-6
PERIOD_BIN_RATIO = 1.01
PERIOD_BINS = 1700
_LOG_BIN_RATIO = math.log(PERIOD_BIN_RATIO)
# Realtime diagnostics turn WARN below this share of ticks with a fresh command in a report's
# window, or this far behind the wall clock [s].
FRESH_SHARE_WARN = 0.9
BEHIND_WARN = 0.05
# diagnostic_msgs/DiagnosticStatus levels, as indices.
OK, WARN, ERROR = 0, 1, 2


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

    def take_window(self, now: float) -> Dict[str, float]:
        """Return the report window's rate and timer periods, and start the next window."""
        elapsed = max(now - self.window_start, 1e-9)
        achieved = self.window_ticks / elapsed
        self.window_ticks = 0
        self.window_start = now
        periods = sorted(self.periods)
        self.periods.clear()

        def quantile(q):
            return periods[min(len(periods) - 1, int(q * len(periods)))] if periods else 0.0

        return {'achieved_rate_hz': achieved, 'period_p50_s': quantile(0.5),
                'period_p99_s': quantile(0.99), 'period_max_s': periods[-1] if periods else 0.0}

    def run_figures(self) -> Dict[str, float]:
        """
        Return the figures of the whole run, from the first advanced tick.

        ticks - 1 steps took ``run_wall_time_s``; the timer periods of the whole run.
        """
        run = self.periods.run
        return {'run_wall_time_s': self.run_wall_time, 'run_period_count': run.count,
                'run_period_p50_s': run.quantile(0.5), 'run_period_p99_s': run.quantile(0.99),
                'run_period_max_s': run.max}


def plant_status(status: str, *, failed: bool, realtime: bool, silent: bool, silence: float,
                 delays: Dict[str, float], max_delay: float, behind: float) -> Tuple[int, str]:
    """
    Return the plant's diagnostics level (``OK``, ``WARN``, ``ERROR``) and message.

    ERROR when the loop failed; WARN while waiting, when a realtime controller is silent, when
    fewer than ``FRESH_SHARE_WARN`` of the window's ticks held a fresh command, or when the
    simulation is more than ``BEHIND_WARN`` s behind the wall clock.
    """
    if failed:
        return ERROR, status
    if realtime and silent:
        return WARN, f'{status}; no command for {silence:.3f} s: holding f = 0'
    if status.startswith('waiting'):
        return WARN, status
    if realtime and delays['window_ticks'] and delays['fresh_share'] < FRESH_SHARE_WARN:
        return WARN, (f'{status}; only {100 * delays["fresh_share"]:.0f} % of the ticks held a '
                      f'fresh command (max_command_delay {max_delay:g} s)')
    if behind > BEHIND_WARN:
        return WARN, f'{status}; {behind:.3f} s behind the wall clock'
    return OK, status
