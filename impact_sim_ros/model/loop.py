"""
The rules of the digital loop that the ROS nodes follow, without ROS: what the plant applies.

A sampled loop holds a force over each tick ``[t_k, t_k+1)``. With a delay of d whole ticks
that force is the law at the state of tick k - d (``doc/MODEL.md``, "The digital loop"). The
realtime plant decides at every tick which command it holds, by two rules:

- **Newest state.** Of the commands that came since the last tick, only the one answering the
  newest state counts; the controller likewise (``newest_valid``) answers only the newest of the
  states waiting for it, so a backlog is skipped, never worked through.
- **Freshness.** A command is applied only while the state it answers is recent: its delay
  ``t_k - t_answered`` (simulation time) is at most ``max_command_delay``. An older one is
  stale: the plant holds f = 0 instead and counts it (``CommandFreshness``). Commands answering
  a state from before the start or the last reset never count.

Every tick's decision goes on ``/plant/applied`` (``geometry_msgs/msg/Vector3Stamped``, in
``impact_sim_ros.contract``), one message per tick, published before the state it leads to:

- ``header.stamp`` = t_k, the stamp of the state the tick starts from (the force is held over
  ``[t_k, t_k+1)``); ``header.frame_id`` = ``world``;
- ``vector.x`` = f [N], the force held (0 unless a command was applied);
- ``vector.y`` = the delay of the newest command the plant had, t_k - t_answered [s] (NaN when
  it had none since the start or the last reset);
- ``vector.z`` = what the plant did: ``APPLIED_FRESH`` (0: held that command),
  ``APPLIED_NONE`` (1: no command yet: f = 0) or ``APPLIED_STALE`` (2: the newest command was
  older than ``max_command_delay``: f = 0).

With it a log says exactly which force each tick held, so the analysis of a realtime log is as
exact as that of a lockstep one.

The offline sampled loop (``simulation.simulate(control='sampled', delay=d)``) holds the law of
a fixed delay exactly: ``held_force``, with ``check_delay`` for its rule. The lockstep plant
holds the same (``LockstepAnswers``): the command answering the state of tick k - d over tick
k, f = 0 while k < d (code none), so that a lockstep recording with ``delay_ticks`` = d is the
offline loop of delay d, state by state.
"""

from dataclasses import dataclass
import math
from typing import Callable, Dict, Generic, List, NamedTuple, Optional, Sequence, Tuple, TypeVar

from impact_sim_ros.contract import APPLIED_FRESH, APPLIED_NONE, APPLIED_STALE
from impact_sim_ros.errors import LoopError, ParameterError
import numpy as np

Message = TypeVar('Message')
Parsed = TypeVar('Parsed')
Payload = TypeVar('Payload')


def check_delay(delay) -> int:
    """
    Return a loop delay as the whole number of ticks it must be.

    The delay d of ``MODEL.md`` counts ticks between a state and the tick that first holds the
    command answering it: an integer >= 0 (0 is lockstep).

    Raises
    ------
    ParameterError
        Naming the value and the rule.

    """
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ParameterError(f'delay = {delay!r} must be a whole number of ticks >= 0')
    return int(delay)


def held_force(laws, tick: int, delay: int) -> float:
    """
    Return the force a loop of ``delay`` ticks holds over tick ``tick`` (``MODEL.md``).

    ``laws[j]`` is the control law at the state of tick j: the force held over
    ``[t_k, t_k+1)`` is the law at tick k - d, and 0 while k < d (no command has come yet).
    """
    return laws[tick - delay] if tick >= delay else 0.0


def newest_valid(taken: Sequence[Message], parse: Callable[[Message], Parsed]
                 ) -> Tuple[Optional[Parsed], int, List[ValueError]]:
    """
    Return the newest valid one of the messages ``taken`` (in order of arrival), parsed.

    The states the controller finds waiting are published in stamp order on one reliable
    topic, so the last one taken is the newest. They are parsed from the newest back until one
    is valid (``parse`` raises ``ValueError`` for one that is not); the older ones are skipped
    unread. Returned: that one parsed (None if none is valid), the number skipped, and the
    errors of the newer invalid ones.
    """
    errors: List[ValueError] = []
    for index in range(len(taken) - 1, -1, -1):
        try:
            return parse(taken[index]), index, errors
        except ValueError as error:
            errors.append(error)
    return None, 0, errors


class Command(NamedTuple):
    """A valid command as the plant holds it: the stamp of the state it answers, and f."""

    stamp_ns: int
    force: float


class Applied(NamedTuple):
    """What the plant held over one tick (the payload of ``/plant/applied``)."""

    force: float
    delay_ns: Optional[int]  # t_k - t_answered of the newest command; None: no command
    code: int

    @property
    def delay_s(self) -> float:
        """Return the delay [s], NaN without a command."""
        return math.nan if self.delay_ns is None else self.delay_ns * 1e-9


@dataclass
class CommandFreshness:
    """
    The realtime plant's choice of the force of each tick (module docstring).

    Parameters
    ----------
    max_delay_ns : int
        A command whose state is older than this at the tick [ns of simulation time] is
        stale.

    """

    max_delay_ns: int
    held: Optional[Command] = None
    # Commands answering states stamped before this (the start, a reset) never count.
    fresh_from_ns: int = 0

    def offer(self, command: Command, published_ns: int) -> bool:
        """
        Take a command in; return False if it answers no state the plant can use.

        Usable: it answers a state published since ``fresh_from_ns`` (``published_ns`` is the
        stamp of the newest state published) and is newer than the one held.
        """
        if command.stamp_ns < self.fresh_from_ns or command.stamp_ns > published_ns:
            return False
        if self.held is not None and command.stamp_ns < self.held.stamp_ns:
            return False
        self.held = command
        return True

    def restart(self, fresh_from_ns: int) -> None:
        """Forget the held command: from now on only answers to states from ``fresh_from_ns``."""
        self.held = None
        self.fresh_from_ns = fresh_from_ns

    def apply(self, tick_ns: int) -> Applied:
        """Return what the tick starting at ``tick_ns`` holds."""
        held = self.held
        if held is None:
            return Applied(0.0, None, APPLIED_NONE)
        delay = tick_ns - held.stamp_ns
        if delay > self.max_delay_ns:
            return Applied(0.0, delay, APPLIED_STALE)
        return Applied(held.force, delay, APPLIED_FRESH)


class LockstepAnswers(Generic[Payload]):
    """
    The lockstep plant's rule: which command each tick holds, with a fixed delay of d ticks.

    Ticks count from the start or the last reset (``restart``): the force held over tick k is
    the command answering the state of tick k - d, and 0 while k < d (``held_force``). So the
    plant steps a tick k < d at once and a later one once it holds the answer to state k - d:
    it runs d states ahead of the controller, d + 1 states waiting for their answers. d = 0 is
    plain lockstep: each state waits for its own answer.

    The answers must come in the order of the states. The package's controller answers only the
    newest of the states waiting for it unless ``answer_every_state`` is true; with d > 0 it
    would so skip states, and the plant would wait for ever for an answer that never comes. An
    answer to a later waiting state while an earlier one has none is that skip: ``offer``
    raises ``LoopError`` saying so, instead of a silent hang.
    """

    def __init__(self, delay: int):
        self.delay = check_delay(delay)
        self.restart()

    def restart(self) -> None:
        """Start counting ticks afresh (the start, a reset): no state published, none answered."""
        self.tick = 0  # the tick the plant steps next, since the start or the last reset
        self.published = 0  # states published since then (the state of tick j is the j-th)
        self.answered = 0  # the states answered, in order: 0 .. answered - 1
        self.stamps: Dict[int, int] = {}  # tick -> stamp [ns], until its answer is held
        self.payloads: Dict[int, Payload] = {}  # tick -> its message, until answered
        self.ticks_of: Dict[int, int] = {}  # stamp -> tick of the states waiting for an answer
        self.laws: Dict[int, float] = {}  # tick -> the force answering its state, until held

    @property
    def newest_ns(self) -> Optional[int]:
        """Return the stamp of the newest state published since the restart (None: none)."""
        return self.stamps.get(self.published - 1) if self.published else None

    @property
    def awaited_ns(self) -> Optional[int]:
        """Return the stamp of the state whose answer the next tick needs and lacks, or None."""
        needed = self.tick - self.delay
        if needed < 0 or needed in self.laws or needed >= self.published:
            return None
        return self.stamps[needed]

    def waiting(self, before: Optional[int] = None) -> List[Payload]:
        """
        Return the messages of the states published and not answered, oldest first.

        ``before``: only those among the first ``before`` states published since the restart.
        """
        last = self.published if before is None else min(before, self.published)
        return [self.payloads[tick] for tick in range(self.answered, last)]

    def publish(self, stamp_ns: int, payload: Payload) -> None:
        """Note that the state of the next tick went out, stamped ``stamp_ns``."""
        tick = self.published
        self.stamps[tick] = stamp_ns
        self.payloads[tick] = payload
        self.ticks_of[stamp_ns] = tick
        self.published += 1

    def offer(self, command: Command) -> bool:
        """
        Take a command in; return False if it answers no state waiting for an answer.

        Raises
        ------
        LoopError
            If it answers a later state than the oldest one waiting: the controller skipped
            that one (the class docstring).

        """
        tick = self.ticks_of.get(command.stamp_ns)
        if tick is None:
            # A state answered already (a re-sent one answered twice), or from before a reset.
            return False
        if tick != self.answered:
            skipped = self.stamps[self.answered]
            raise LoopError(
                f'the controller answered the state stamped {command.stamp_ns * 1e-9:.6f} s '
                f'before the state stamped {skipped * 1e-9:.6f} s: with delay_ticks = '
                f'{self.delay} the plant holds the answer to every state, in order; set the '
                "controller's answer_every_state:=true (and let the plant's min_subscribers "
                'count the controller, so that it gets the first state)')
        del self.ticks_of[command.stamp_ns]
        del self.payloads[tick]
        self.laws[tick] = command.force
        self.answered += 1
        return True

    def held(self, tick_ns: int) -> Optional[Applied]:
        """Return what the next tick (from the state stamped ``tick_ns``) holds; None: wait."""
        needed = self.tick - self.delay
        if needed >= 0 and needed not in self.laws:
            return None
        force = held_force(self.laws, self.tick, self.delay)
        if needed < 0:
            return Applied(force, None, APPLIED_NONE)
        return Applied(force, tick_ns - self.stamps[needed], APPLIED_FRESH)

    def stepped(self) -> None:
        """Note that the plant stepped the tick ``held`` gave the force of."""
        needed = self.tick - self.delay
        if needed >= 0:
            del self.laws[needed]
            del self.stamps[needed]
        self.tick += 1


def max_delay_ns(seconds: float) -> int:
    """Return a ``max_command_delay`` [s] as the integer bound the rule uses [ns]."""
    return int(round(seconds * 1e9))


class DelayWindow:
    """
    The delays and decisions of the ticks since the last report, for the diagnostics.

    ``add`` takes each tick's ``Applied``; ``report`` returns the figures and starts anew.
    """

    def __init__(self):
        self.delays: List[float] = []
        self.counts = [0, 0, 0]

    def add(self, applied: Applied) -> None:
        self.counts[applied.code] += 1
        if applied.delay_ns is not None:
            self.delays.append(applied.delay_ns * 1e-9)

    def report(self) -> dict:
        """Return ``command_delay_p50_s``, ``_p99_s``, ``_max_s`` and the tick counts."""
        delays = sorted(self.delays)
        ticks = sum(self.counts)

        def quantile(q: float) -> float:
            if not delays:
                return math.nan
            return delays[min(len(delays) - 1, int(q * len(delays)))]

        figures = {
            'command_delay_p50_s': quantile(0.5),
            'command_delay_p99_s': quantile(0.99),
            'command_delay_max_s': delays[-1] if delays else math.nan,
            'window_ticks': ticks,
            'window_fresh_ticks': self.counts[APPLIED_FRESH],
            'window_stale_ticks': self.counts[APPLIED_STALE],
            'window_no_command_ticks': self.counts[APPLIED_NONE],
            'fresh_share': self.counts[APPLIED_FRESH] / ticks if ticks else math.nan,
        }
        self.delays = []
        self.counts = [0, 0, 0]
        return figures
