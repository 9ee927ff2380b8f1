"""
The plant node: integrates the manipulator-wall dynamics and publishes its state.

Modes (``mode``, read-only):

- ``realtime``: ticks at ``rate_hz`` on the steady clock. Each tick advances the plant by
  1 / rate_hz with the latest valid command held and publishes the state. Simulation time stays
  locked to wall time: when a tick comes late, the missed ticks are integrated and published
  too, so the state stream has no gaps. A command older than ``command_timeout`` (or none yet)
  gives f = 0, counted as stale.

  The ticks run in a thread of their own (``_Ticker``, sleeping to absolute deadlines), not as
  an rclpy timer, and each tick takes the commands that came since the last one straight from
  the subscription (in a ``support.PolledGroup``, which the executor never takes from): an
  rclpy executor wake costs about 150 us of Python per entity ready, twice a tick with a timer
  and a subscription, which on a 2-core machine shared with the controller made the timer late
  (p99 period 2-3 ms at 1 kHz). The executor thread serves the services, the parameters and
  the diagnostics; ``lock`` keeps them and the ticks apart.
- ``lockstep``: deterministic. Publish state k and /clock, wait for the command stamped k, then
  advance. It runs as fast as the loop allows, and waits (without spinning) for a controller.
  With ``delay_ticks`` = d > 0 the force held over tick k is the command answering the state of
  tick k - d, f = 0 while k < d (``model.loop.LockstepAnswers``; ticks count from the start or
  the last reset): the plant runs d states ahead of the controller, which must answer every
  state in order (its ``answer_every_state``). A controller that skips one stops the loop with
  an error saying so (diagnostics ERROR, until a reset). Commands are taken in while the loop is
  paused (or a tick failed), so that none in flight is lost; only a finished plant ignores them.
  A thread of its own (``support.SubscriptionWaiter``) waits on the command subscription alone
  and steps the plant for each command: the node's executor, with its nine services, timers and
  QoS event handlers in every wait, cost 2.5 times the CPU of a step (415 us against 166 us a
  step, 0.63-0.78 of a bare ping-pong's rate against 0.93).

Services: ``~/reset`` (std_srvs/Trigger) returns to the initial state, simulation time going
on (in lockstep the initial state takes the next tick's stamp); ``~/pause`` (std_srvs/SetBool)
stops and resumes the loop.

Bad input. Commands that are not finite, exceed ``max_force`` or carry other wrench components
are rejected and counted (``rejected_commands``). Physical parameters must keep every tick's
free flight within ``MAX_FREE_STEPS_PER_TICK`` exact steps (a tiny mass or a huge spring is
refused with the rate it gives). A tick whose integration fails all the same (the state leaves
the floating-point range, or the contact needs more than ``MAX_STEPS_PER_TICK`` steps) changes
nothing: the loop stops at the last good state, the diagnostics say why (level ERROR) and a
reset or a change of the plant's parameters lets it go on.
"""

import contextlib
import math
import sys
import threading
import time
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from impact_sim_ros.contract import (
    APPLIED_NONE, APPLIED_STALE, APPLIED_TOPIC, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC,
    FRAME, STATE_TOPIC)
from impact_sim_ros.errors import LoopError, MessageError, ParameterError
from impact_sim_ros.model.loop import (
    Applied, Command, CommandFreshness, DelayWindow, LockstepAnswers, max_delay_ns)
from impact_sim_ros.model.params import InitialState
from impact_sim_ros.model.plant import Plant
from impact_sim_ros.ros.loop_statistics import LoopStatistics, plant_status
from impact_sim_ros.ros.messages import (
    CLOCK_QOS, LOOP_QOS, ns_from_stamp, parse_command, stamp_from_ns, state_message,
    ThrottledWarning)
from impact_sim_ros.ros.parameters import declare, DeclaredTypes, validate_change
from impact_sim_ros.ros.plant_parameters import (
    INITIAL, initial_from, LOOP, MAX_STEPS_PER_TICK, PHYSICS, plant_from, plant_problem, SPECS)
from impact_sim_ros.ros.support import (
    diagnostics, LoopThread, PolledGroup, prepare_realtime, spin_node, SubscriptionWaiter,
    take_waiting)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

# Lockstep re-sends the pending state this often when no command comes: a controller that
# joined late (its subscription matched after the state was sent) then still gets it.
RESEND_PERIOD = 0.5
DIAGNOSTICS_PERIOD = 1.0
# How long a realtime tick leaves the lock to an executor callback waiting for it [s]: a tick
# that is behind takes the lock again at once, which starved the diagnostics at 5 kHz.
EXECUTOR_TURN = 0.0002
LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)


class _Ticker(LoopThread):
    """Call ``tick`` every ``period`` s of the steady clock, on absolute deadlines."""

    def __init__(self, node: Node, period: float, tick, priority: int):
        super().__init__('plant-ticks', node, priority)
        self.period = period
        self.tick = tick

    def loop(self) -> None:
        deadline = time.monotonic()
        while self.running():
            deadline += self.period
            delay = deadline - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            elif delay < -self.period:
                # More than a period behind: the tick integrates the missed ticks at once
                # (locked to wall time), so start the deadlines afresh instead of a burst.
                deadline = time.monotonic()
            try:
                self.tick()
            except Exception as error:  # noqa: B902 - the ticks must outlive one bad tick
                self.report('in a tick', error)


def _warm_up(plant: Plant) -> None:
    """
    Step a copy of ``plant`` through free flight and contact once, and throw it away.

    The first step of each kind loads and builds what it needs (modules, the matrix
    exponential's tables); done here, that happens before the loop starts, not in its first
    ticks, and before the memory is locked.
    """
    for x1 in (-0.1, 1e-3):
        copy = Plant(plant.params, InitialState(x1=x1, v1=0.0, x2=0.0, v2=0.0), plant.rate_hz)
        try:
            copy.step(0.0)
        except Exception:  # noqa: B902 - a warm-up only; the loop reports its own failures
            pass


class PlantNode(DeclaredTypes, Node):
    """Thin ROS wrapper around ``impact_sim_ros.model.plant.Plant``."""

    parameter_specs = SPECS

    def __init__(self, **kwargs):
        super().__init__('plant', **kwargs)
        values = declare(self, PHYSICS + INITIAL + LOOP)
        problem = plant_problem(values)
        if problem:
            raise ParameterError(problem)
        self.mode = values['mode']
        self.rate_hz = values['rate_hz']
        self.plant = Plant(plant_from(values), initial_from(values), self.rate_hz)
        self.plant.integrator.max_steps = MAX_STEPS_PER_TICK
        self.command_timeout = values['command_timeout']
        self.freshness = CommandFreshness(max_delay_ns(values['max_command_delay']))
        self.delay_ticks = values['delay_ticks']
        # Lockstep: the states waiting for their answers, and which answer each tick holds.
        self.answers = LockstepAnswers(self.delay_ticks)
        self.max_force = values['max_force']
        self.duration = values['duration']
        self.min_subscribers = values['min_subscribers']
        self.paused = values['start_paused']
        self.stats = LoopStatistics()
        self.delays = DelayWindow()
        self.warn_rejected = ThrottledWarning(self.get_logger(), 'rejected command')
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self.state_publisher = self.create_publisher(JointState, STATE_TOPIC, LOOP_QOS)
        self.clock_publisher = self.create_publisher(ClockMessage, CLOCK_TOPIC, CLOCK_QOS)
        self.applied_publisher = self.create_publisher(Vector3Stamped, APPLIED_TOPIC, LOOP_QOS)
        self.applied_message = Vector3Stamped()
        self.applied_message.header.frame_id = FRAME
        self.diagnostics_publisher = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.lock = threading.RLock()
        # Executor callbacks waiting for ``lock`` (``_executor_turn``).
        self.executor_waiting = 0
        # Never taken by the executor: polled by the ticks in realtime, waited on by a thread
        # of its own in lockstep (module docstring).
        self.command_subscription = self.create_subscription(
            WrenchStamped, COMMAND_TOPIC, self._on_command, LOOP_QOS,
            callback_group=PolledGroup())
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_service(SetBool, '~/pause', self._on_pause)

        # Wall-time timers: the plant is the clock's source and must not wait on /clock.
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        # Realtime: when the controller was last heard from (a command, or the start or a
        # resume of the loop, from which its silence counts) [monotonic s].
        self.heard_at: Optional[float] = None
        self.pending_stamp_ns: Optional[int] = None
        self.pending_since = time.monotonic()
        # Lockstep: the stamp of the state whose command is overdue, while waiting for it.
        self.waiting_for_ns: Optional[int] = None
        self.started = False
        self.finished = False
        # Realtime: the controller silent for over command_timeout, since that simulation time.
        self.silent = False
        self.silent_since: Optional[float] = None
        self.last_step_at: Optional[float] = None
        # Realtime, before the first tick: the state subscribers when the first state went out.
        self.gate_matched = 0
        # Why the loop stopped (a tick that could not be integrated, a controller that skipped
        # a state: it waits for a reset), or None; whether a change of the plant's parameters
        # tries the failed tick again (not after a skipped state).
        self.failure: Optional[str] = None
        self.retry_on_change = True
        self.status = 'starting'
        self.wall_start: Optional[float] = None
        self.tick_at_start = 0
        self.ticker: Optional[LoopThread] = None
        priority = values['realtime_priority']
        _warm_up(self.plant)
        priority = prepare_realtime(self, priority)
        if self.mode == 'realtime':
            self.ticker = _Ticker(self, 1.0 / self.rate_hz, self._locked_realtime_tick,
                                  priority)
        else:
            self.ticker = SubscriptionWaiter('plant-commands', self, self.command_subscription,
                                             self._locked_commands, priority)
            self.tick_timer = self.create_timer(0.02, self._on_lockstep_watchdog,
                                                clock=self.steady)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=self.steady)
        delay = f', delay {self.delay_ticks} ticks' if self.delay_ticks else ''
        self.get_logger().info(
            f'plant ready: mode {self.mode}, {self.rate_hz:g} Hz{delay}, '
            f'{"paused" if self.paused else "running"}')
        if self.ticker is not None:
            self.ticker.start()

    def destroy_node(self):
        """Stop the ticks (or the command thread) before the node's entities go."""
        if self.ticker is not None:
            self.ticker.stop()
        return super().destroy_node()

    # -- parameters ---------------------------------------------------------------------

    def _validate_parameters(self, parameters):
        return validate_change(parameters, SPECS, plant_problem,
                               lambda name: self.get_parameter(name).value,
                               self.describe_parameter)

    def _apply_parameters(self, parameters):
        with self._executor_turn():
            self._apply_parameters_locked(parameters)

    def _apply_parameters_locked(self, parameters):
        names = {parameter.name for parameter in parameters}
        values = {name: self.get_parameter(name).value for name in SPECS}
        if names & {spec.name for spec in PHYSICS}:
            self.plant.set_params(plant_from(values))
        if names & {spec.name for spec in INITIAL}:
            self.plant.initial = initial_from(values)
        self.command_timeout = values['command_timeout']
        self.freshness.max_delay_ns = max_delay_ns(values['max_command_delay'])
        self.max_force = values['max_force']
        self.duration = values['duration']
        resume = False
        if (self.failure is not None and self.retry_on_change
                and names & {spec.name for spec in PHYSICS}):
            self.get_logger().info('plant parameters changed: trying the failed tick again')
            self.failure = None
            resume = True
        if self.finished and not self._done():
            # A longer (or no) duration: the run goes on from where it stopped.
            self.finished = False
            resume = True
        if resume:
            self._resume()

    def _resume(self) -> None:
        """Go on after a stop (finish, failure): re-anchor wall time, go on or re-send."""
        self.status = 'running' if not self.paused else 'paused'
        # Re-anchor wall time so that the stop is not integrated as missed ticks.
        self.wall_start = None
        self.heard_at = None
        if self.mode == 'lockstep' and self.started and not self.finished:
            self._lockstep_go(resend=True)

    # -- services -------------------------------------------------------------------------

    def _on_reset(self, request, response):
        with self._executor_turn():
            return self._reset(response)

    def _reset(self, response):
        self.plant.reset()
        failed, self.failure = self.failure, None
        if self.mode == 'lockstep' and self.started:
            # The pending state was sent and its command may be on the way: stamped with the
            # old state's stamp, it would be applied to the initial state. Give the initial
            # state the next stamp instead, so that command is ignored as answering no state.
            self.plant.tick += 1
        # Realtime: a command answering a state from before the reset must not act on the
        # initial state; the controller's answer to the next state will.
        self.freshness.restart(self.plant.stamp_ns + 1)
        # Lockstep: the ticks count afresh, f = 0 for the first delay_ticks of them again.
        self.answers.restart()
        response.success = True
        response.message = f'reset to the initial state at t = {self.plant.time:.6f} s'
        if failed is not None:
            self.wall_start = None
            self.status = 'running'
        if self.mode == 'lockstep' and self.started:
            self._lockstep_go()
        return response

    def _on_pause(self, request, response):
        with self._executor_turn():
            return self._pause(request, response)

    def _pause(self, request, response):
        was_paused = self.paused
        self.paused = bool(request.data)
        self.last_step_at = None  # a pause is no step period
        response.success = True
        # The state last published is the one stamped with the plant's time.
        response.message = (f'{"paused" if self.paused else "running"} at t = '
                            f'{self.plant.time:.9f} s (tick {self.plant.tick})')
        if was_paused and not self.paused:
            # Re-anchor wall time so that the pause is not integrated as missed ticks, and
            # count the controller's silence from the resume: a pause is not silence.
            self.wall_start = None
            self.heard_at = None
            if self.mode == 'lockstep' and self.started:
                self._lockstep_go(resend=True)
        return response

    # -- commands -------------------------------------------------------------------------

    def _on_command(self, message: WrenchStamped, received_at: Optional[float] = None):
        """Take one command; ``received_at``: when it arrived (monotonic), default now."""
        try:
            force = parse_command(message, self.max_force)
        except MessageError as error:
            self.stats.rejected_commands += 1
            self.warn_rejected(error)
            return
        stamp_ns = ns_from_stamp(message.header.stamp)
        if self.mode == 'realtime':
            published = -1 if self.pending_stamp_ns is None else self.pending_stamp_ns
            if not self.freshness.offer(Command(stamp_ns, force), published):
                # It answers no state of this run since the start or the last reset (or one
                # not published yet), or one older than the command held.
                self.stats.ignored_commands += 1
                return
            received_at = time.monotonic() if received_at is None else received_at
            self.heard_at = received_at if self.heard_at is None else max(self.heard_at,
                                                                          received_at)
            return
        try:
            taken = not self.finished and self.answers.offer(Command(stamp_ns, force))
        except LoopError as error:
            self._stop_loop(str(error))
            return
        if not taken:
            # An answer to a state already advanced past (a re-sent state answered twice), to
            # one from before a reset, or to a finished plant.
            self.stats.ignored_commands += 1
            return
        self._lockstep_ticks()

    # -- the loops ------------------------------------------------------------------------

    def _lockstep_go(self, resend: bool = False) -> None:
        """
        Lockstep: publish the current state unless it went out, then step what the plant holds.

        ``resend``: if the plant then still waits for an answer, send the states that went out
        before this call and wait for one again (after a pause or a finish: a controller may
        have missed them, or answered them to a finished plant, which ignored the answers).
        Not the states this call sent: after a reset while paused the initial state would go
        out twice.
        """
        if self.paused or self.failure is not None:
            return
        sent_before = self.answers.published
        if self.answers.newest_ns != self.plant.stamp_ns:
            self._publish_state()
        self._lockstep_ticks()
        if resend and not self.finished and self.answers.awaited_ns is not None and sent_before:
            self._resend_waiting(sent_before)

    def _lockstep_ticks(self) -> None:
        """Lockstep: step every tick whose force the plant holds (``LockstepAnswers``)."""
        while not (self.paused or self.finished or self.failure is not None):
            applied = self.answers.held(self.plant.stamp_ns)
            if applied is None:
                return  # the answer to the state of tick k - d has not come yet
            now = time.monotonic()
            if self.last_step_at is not None:
                # Lockstep's period: the wall time of one step of the loop, state to state.
                self.stats.periods.append(now - self.last_step_at)
            self.last_step_at = now
            self._publish_applied(applied)
            if not self._advance(applied.force):
                return
            self.answers.stepped()
            self._publish_state()

    def _resend_waiting(self, before: Optional[int] = None) -> None:
        """
        Lockstep: send the states that wait for an answer again (a controller missed them).

        ``before``: only those of the first ``before`` states published since the restart.
        """
        clock = ClockMessage()
        clock.clock = stamp_from_ns(self.plant.stamp_ns)
        self.clock_publisher.publish(clock)
        for message in self.answers.waiting(before):
            self.state_publisher.publish(message)
        self.pending_since = time.monotonic()

    def _stop_loop(self, reason: str) -> None:
        """Stop the lockstep loop for a controller that skipped a state, until a reset."""
        self.failure = reason
        self.retry_on_change = False
        # Every answer from now on is ignored: the states waiting are forgotten.
        self.answers.restart()
        self.status = f'stopped at t = {self.plant.time:.6f} s: {reason}'
        self.get_logger().error(f'the loop is stopped at t = {self.plant.time:.6f} s (call '
                                f'~/reset to start again): {reason}')

    def _advance(self, force: float) -> bool:
        """Step the plant one tick; on a failure stop the loop at the last good state."""
        try:
            self.plant.step(force)
        except Exception as error:  # noqa: B902 - Plant.step keeps its state when it raises
            # Whatever the integrator or NumPy raise for values they cannot handle, the node
            # must stay up: report it and wait for a reset or new parameters.
            self.failure = f'{type(error).__name__}: {error}'
            self.retry_on_change = True
            self.status = f'stopped at t = {self.plant.time:.6f} s: {self.failure}'
            self.get_logger().error(
                f'the tick from t = {self.plant.time:.6f} s with f = {force!r} N cannot be '
                f'integrated, the loop is stopped (call ~/reset or change the plant '
                f'parameters): {self.failure}')
            return False
        self.stats.ticks += 1
        self.stats.window_ticks += 1
        return True

    def _done(self) -> bool:
        return self.duration > 0.0 and self.plant.time >= self.duration - 0.5 / self.rate_hz

    def _publish_applied(self, applied: Applied) -> None:
        """Publish what the tick from the current state holds (``/plant/applied``)."""
        message = self.applied_message
        sec, nanosec = divmod(self.plant.stamp_ns, 1_000_000_000)
        message.header.stamp.sec = sec
        message.header.stamp.nanosec = nanosec
        message.vector.x = applied.force
        message.vector.y = applied.delay_s
        message.vector.z = float(applied.code)
        self.applied_publisher.publish(message)

    def _publish_state(self) -> None:
        stamp_ns = self.plant.stamp_ns
        clock = ClockMessage()
        clock.clock = stamp_from_ns(stamp_ns)
        self.clock_publisher.publish(clock)
        message = state_message(stamp_ns, self.plant.state, self.plant.fw)
        self.state_publisher.publish(message)
        if self.mode == 'lockstep':
            self.answers.publish(stamp_ns, message)
        self.pending_stamp_ns = stamp_ns
        self.pending_since = time.monotonic()
        if self._done() and not self.finished:
            self.finished = True
            self.status = 'finished'
            self.get_logger().info(f'duration reached at t = {self.plant.time:.6f} s')

    def _locked_commands(self, messages) -> None:
        with self.lock:
            for message in messages:
                self._on_command(message)

    def _on_lockstep_watchdog(self):
        with self._executor_turn():
            self._lockstep_watchdog()

    def _lockstep_watchdog(self):
        if self.finished or self.paused or self.failure is not None:
            return
        matched = self.state_publisher.get_subscription_count()
        controllers = self.count_publishers(COMMAND_TOPIC)
        if not self.started:
            if matched >= self.min_subscribers and controllers >= 1:
                self.started = True
                self._set_status('running')
                self._lockstep_go()
            elif controllers == 0:
                self._set_status(f'waiting for a controller (no publisher on {COMMAND_TOPIC}; '
                                 f'{matched} of {self.min_subscribers} subscribers on '
                                 f'{STATE_TOPIC})')
            else:
                self._set_status(f'waiting for subscribers: {matched} of '
                                 f'{self.min_subscribers} on {STATE_TOPIC}')
            return
        awaited = self.answers.awaited_ns
        if awaited is not None and time.monotonic() - self.pending_since > RESEND_PERIOD:
            stamp = f'{awaited / 1e9:.6f} s'
            if controllers == 0:
                self._set_status(f'waiting for a controller to answer the state stamped {stamp} '
                                 f'(no publisher on {COMMAND_TOPIC})')
            else:
                self._set_status(f'waiting for the command stamped {stamp} from the '
                                 f'controller ({controllers} publisher(s) on {COMMAND_TOPIC})')
                self._resend_waiting()
            self.waiting_for_ns = awaited
        elif awaited != self.waiting_for_ns:
            # Running again once a command advanced the loop, not merely after a re-send.
            self.waiting_for_ns = None
            self._set_status('running')

    def _take_commands(self) -> None:
        """Realtime: take the commands that came since the last tick, in order of arrival."""
        for message, info in take_waiting(self.command_subscription):
            # DDS's reception time (system clock): a tick that comes late must not take a
            # command that waited for it for fresh.
            received_ns = info.get('received_timestamp') or time.time_ns()
            age = max(0.0, (time.time_ns() - received_ns) * 1e-9)
            self._on_command(message, time.monotonic() - age)

    def _locked_realtime_tick(self) -> None:
        with self.lock:
            self._take_commands()
            self._on_realtime_tick()
        if self.executor_waiting:
            # A tick that is behind goes on at once; without this pause the executor's
            # callbacks (diagnostics, services) would not get the lock while it catches up.
            time.sleep(EXECUTOR_TURN)

    @contextlib.contextmanager
    def _executor_turn(self):
        """Hold the lock for an executor callback; the ticks let it in (``EXECUTOR_TURN``)."""
        self.executor_waiting += 1
        try:
            with self.lock:
                yield
        finally:
            self.executor_waiting -= 1

    def _on_realtime_tick(self):
        now = time.monotonic()
        stats = self.stats
        if stats.last_callback is not None:
            stats.periods.append(now - stats.last_callback)
        stats.last_callback = now
        if self.failure is not None:
            return
        if self.paused or self.finished:
            self.status = 'paused' if self.paused else 'finished'
            return
        if not self.started:
            self._realtime_gate(now)
            return
        if self.wall_start is None:
            # The loop (re)starts from the state last published, whose answer may be held.
            self.wall_start = now
            self.tick_at_start = self.plant.tick
            self.heard_at = now if self.heard_at is None else self.heard_at
            self.status = 'running'
            return
        due = self.tick_at_start + int((now - self.wall_start) * self.rate_hz)
        if due - self.plant.tick > 1:
            stats.late_ticks += due - self.plant.tick - 1
        # The controller's silence is counted from the last state it was given, so that a late
        # tick (the plant's own stall, during which no state went out) is not silence.
        silent = self.pending_since - self.heard_at > self.command_timeout
        if silent != self.silent:
            self._on_silence_change(silent)
        while self.plant.tick < due and not self.finished:
            applied = self.freshness.apply(self.plant.stamp_ns)
            self.delays.add(applied)
            if applied.code == APPLIED_STALE:
                stats.stale_commands += 1
            elif applied.code == APPLIED_NONE:
                stats.no_command_ticks += 1
            self._publish_applied(applied)
            if not self._advance(applied.force):
                break
            self._publish_state()

    def _realtime_gate(self, now: float) -> None:
        """
        Before the first tick: publish the first state until the controller has answered it.

        The loop must not start silent (f = 0 held while the controller is still connecting).
        The state goes out once ``min_subscribers`` matched, again when one more matches, and
        every ``RESEND_PERIOD`` for a controller whose subscription matched before its
        command publisher did.
        """
        matched = self.state_publisher.get_subscription_count()
        if matched < self.min_subscribers:
            self._set_status(f'waiting for subscribers: {matched} of {self.min_subscribers} '
                             f'on {STATE_TOPIC}')
            return
        if self.freshness.held is not None:
            self.started = True
            self.wall_start = now
            self.tick_at_start = self.plant.tick
            self.heard_at = now
            self._set_status('running')
            self.get_logger().info(
                f'the controller answered the state stamped {self.pending_stamp_ns / 1e9:.6f} '
                's: the loop runs')
            return
        if (self.pending_stamp_ns is None or matched > self.gate_matched
                or now - self.pending_since > RESEND_PERIOD):
            # Again at once for a subscriber that matched since (the controller, maybe).
            self.gate_matched = matched
            self._publish_state()
        controllers = self.count_publishers(COMMAND_TOPIC)
        if controllers == 0:
            self._set_status(f'waiting for a controller (no publisher on {COMMAND_TOPIC})')
        else:
            self._set_status(f'waiting for the controller to answer the state stamped '
                             f'{self.pending_stamp_ns / 1e9:.6f} s')

    def _on_silence_change(self, silent: bool) -> None:
        """Log when the realtime controller goes silent for over ``command_timeout``, and back."""
        self.silent = silent
        if silent:
            self.get_logger().warn(
                f'no command for {self.pending_since - self.heard_at:.3f} s after a state '
                f'(command_timeout {self.command_timeout:g} s): holding f = 0 once the last '
                f'command is older than max_command_delay, from t = {self.plant.time:.6f} s')
        elif self.silent_since is not None:
            self.get_logger().info(
                f'commands again at t = {self.plant.time:.6f} s after '
                f'{self.plant.time - self.silent_since:.3f} s of silence')
        self.silent_since = self.plant.time if silent else None

    def _set_status(self, status: str) -> None:
        """Set the status the diagnostics report; log a waiting one when it first appears."""
        if status != self.status and status.startswith('waiting'):
            self.get_logger().info(status)
        self.status = status

    # -- diagnostics ----------------------------------------------------------------------

    def _publish_diagnostics(self):
        with self._executor_turn():
            self._publish_diagnostics_locked()

    def _publish_diagnostics_locked(self):
        now = time.monotonic()
        window = self.stats.take_window(now)
        silence = (self.pending_since - self.heard_at) if self.heard_at is not None else math.inf
        delays = self.delays.report()
        # How far the simulation is behind the wall clock (realtime): the ticks due and not
        # integrated yet. A plant that keeps up is at most a tick behind.
        behind = 0.0
        if (self.mode == 'realtime' and self.wall_start is not None and not self.paused
                and not self.finished and self.failure is None):
            due = self.tick_at_start + int((now - self.wall_start) * self.rate_hz)
            behind = max(0, due - self.plant.tick) / self.rate_hz
        level, message = plant_status(
            self.status, failed=self.failure is not None,
            realtime=self.mode == 'realtime', silent=self.silent and not self.paused,
            silence=silence, delays=delays, max_delay=self.freshness.max_delay_ns / 1e9,
            behind=behind)
        stats = self.stats
        figures = {
            'mode': self.mode, 'rate_hz': self.rate_hz, **window,
            'late_ticks': stats.late_ticks, 'ticks': stats.ticks,
            'command_silence_s': silence, 'stale_commands': stats.stale_commands,
            'no_command_ticks': stats.no_command_ticks,
            'max_command_delay_s': self.freshness.max_delay_ns / 1e9,
            'behind_s': behind, **delays,
            'rejected_commands': stats.rejected_commands,
            'ignored_commands': stats.ignored_commands,
            'sim_time_s': self.plant.time, 'paused': self.paused, 'finished': self.finished,
            'contact': self.plant.contact, 'failure': self.failure or '',
            **stats.run_figures(),
        }
        self.diagnostics_publisher.publish(diagnostics(self, LEVELS[level], message, figures))


def main(args=None):
    return spin_node(PlantNode, 'plant', args)


if __name__ == '__main__':
    sys.exit(main())
