"""
``impact-sim run``: the ROS 2 closed loop, recorded: recorder, plant, controller as processes.

The processes are the executables that ``ros2 run impact_sim_ros <exe>`` starts, found the
same way: ``<prefix>/lib/impact_sim_ros/<exe>``, the prefix from the ament index (so
AMENT_PREFIX_PATH must name the install or venv prefix). The verb itself is an rclpy node in
this process: it receives ``/plant/state``, shows the progress, and stops the processes when
the plant has reached ``duration``. rclpy is imported only when the verb runs, so that
``impact-sim simulate`` stays free of ROS. The ROS environment (ROS_DOMAIN_ID,
ROS_AUTOMATIC_DISCOVERY_RANGE, RMW_IMPLEMENTATION, ...) is passed on unchanged.

Start sequence (``impact_sim_ros.orchestration``: ``start_children``, ``wait_until_ready``):

1. The run folder gets ``params.yaml``, the only parameter file the processes read.
2. This node subscribes to ``/plant/state`` before any state exists.
3. The processes of ``loop_processes`` start in that order: the recorder (writing
   ``recording.mcap`` into the run folder), the plant, the controller. The plant starts paused
   (``start_paused:=true``) and, in lockstep, with ``min_subscribers`` = every
   ``/plant/state`` subscriber of the run, this node and the recorder included.
4. Ready: every process is alive, the endpoints each one lists in ``ready`` are in the ROS
   graph (see ``Monitor.missing_endpoints``, ``impact_sim_ros.ros.monitor``), this node's
   subscription is matched to the plant, ``/plant/pause`` is served, and no second plant or
   controller is in the domain. The recorder creates its ``/diagnostics`` publisher only once
   it has stored the plant's and the controller's parameters and its subscriptions have matched
   their publishers (see ``impact_sim_ros.ros.recorder_node``); the plant's and the
   controller's ``/diagnostics`` publishers are listed too, so that one whose node name is not
   known yet cannot stand in for the recorder's.
5. ``/plant/pause false`` starts the loop. In lockstep the plant then also waits until it has
   matched ``min_subscribers`` state subscribers itself, so no subscriber misses state 0.

The pause is the gate rather than ``min_subscribers`` alone because the realtime mode ignores
``min_subscribers``, and because only a process's endpoints (not a subscriber count) tell that
a given process, such as a recorder with its file open, is ready. The recorder is one more
``Process`` in ``loop_processes`` (before the plant, with its subscriptions in ``ready``): it is
started, waited for and counted in ``min_subscribers`` like the controller.

Stop sequence (``stop_children``): when the last state received is stamped at the duration, on
Ctrl-C (SIGINT), on SIGTERM, when a process exits early or a wait times out. Each process gets
SIGINT in the reverse order of starting (the controller, the plant, then the recorder, which so
sees every message and then finishes its file) and STOP_TIMEOUT s to exit, then SIGKILL; a
second Ctrl-C kills at once. The processes run in process groups of their own, so a Ctrl-C in
the terminal reaches only this process, which stops them in that order; on Linux they also get
SIGTERM if this process dies without stopping them (PR_SET_PDEATHSIG).

Results: ``states.csv`` (the states this node received) and, after a complete run, the
analysis of the recording (``impact_sim_ros.analysis``, as ``impact-sim analyze``):
its summary printed, ``analysis.json`` and ``analysis.png`` beside the log. The verdict does
not change the exit code (0 for a complete run; ``impact-sim analyze LOG`` exits 1 on a
violation or a degraded loop): a realtime run's verdict depends on the machine it ran on as
much as on the code. A recording that is missing or cannot be analysed is an error (exit code
1).
"""

import argparse
import os
import shutil
import signal
import sys
from typing import List, Optional, Tuple

from impact_sim_ros.cli import (
    add_scenario_arguments, check_domain_id, default_run_folder, positive_float, prepare_output,
    ProgressLine, scenario_from_args)
from impact_sim_ros.cli.analyze import analyze_log, AnalyzeOptions
from impact_sim_ros.errors import CommandError, one_line, RunError
from impact_sim_ros.orchestration.closed_loop import (
    follow, Interrupted, loop_processes, RECORDING_FILE, resume_plant, start_children,
    wait_until_ready)
from impact_sim_ros.orchestration.processes import Child, find_executable, stop_children
from impact_sim_ros.ros.monitor import Monitor
from impact_sim_ros.signals import StopSignals

NAME = 'run'
MODES = ('lockstep', 'realtime')
DEFAULT_DURATION = 20.0
DEFAULT_RATE = 1000.0
DEFAULT_MODE = 'lockstep'
PARAMS_FILE = 'params.yaml'
STATES_FILE = 'states.csv'
ANALYSIS_JSON = 'analysis.json'
ANALYSIS_PLOT = 'analysis.png'
EXECUTABLES = ('recorder', 'plant', 'controller')
CSV_HEADER = ('t', 'x1', 'v1', 'x2', 'v2', 'fw')

DESCRIPTION = """\
Run the closed loop as ROS 2 nodes: the recorder, the plant and the controller in processes of
their own (the executables 'ros2 run impact_sim_ros recorder|plant|controller' starts), this
command as a fourth node that follows /plant/state. It starts the recorder first and the plant
paused, waits until every node is up and matched, starts the loop, shows the progress and
stops the processes when the plant reaches --duration (or on Ctrl-C), the recorder last. The
run folder receives params.yaml (the scenario the nodes read), states.csv (t [s], x1 [m],
v1 [m/s], x2 [m], v2 [m/s], fw [N] of every state received), recording.mcap (every message of
the loop, a ROS 2 bag with metadata.yaml beside it), the analysis of the recording as
'impact-sim analyze' makes it (printed, analysis.json, analysis.png) and the nodes' output
(recorder.log, plant.log, controller.log). Needs AMENT_PREFIX_PATH to name the prefix the
package is installed into; ROS_DOMAIN_ID and the other ROS variables apply as usual."""


def add_parser(subparsers):
    """Add the ``run`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='run the ROS 2 nodes (plant, controller) in closed loop and record the states',
        description=DESCRIPTION)
    add_scenario_arguments(parser, '; copied into the run folder')
    parser.add_argument(
        '--duration', type=positive_float('s'), default=DEFAULT_DURATION, metavar='S',
        help=f'simulated time [s]: the plant stops there and the run ends '
             f'(default {DEFAULT_DURATION:g})')
    parser.add_argument(
        '--mode', choices=MODES, default=DEFAULT_MODE,
        help='lockstep: each state waits for its command, deterministic, as fast as the nodes '
             'go; realtime: the plant ticks on the wall clock and holds the latest command '
             f'(default {DEFAULT_MODE})')
    parser.add_argument(
        '--rate', type=positive_float('Hz'), default=DEFAULT_RATE, metavar='HZ',
        help=f'plant tick rate [Hz], one state and one command per tick '
             f'(default {DEFAULT_RATE:g})')
    parser.add_argument(
        '--realtime-priority', type=_priority, default=0, metavar='N',
        help='SCHED_FIFO priority 1-99 for the loop threads of the plant and the controller, '
             'with their memory locked (needs root or CAP_SYS_NICE; refused: one warning and '
             'normal scheduling); 0: normal scheduling (default 0)')
    parser.add_argument(
        '--max-command-delay', type=positive_float('s'), default=None, metavar='S',
        help='realtime: the plant applies a command only while the state it answers is at '
             'most this old [s of simulation time], else holds f = 0 (default: the plant '
             "parameter's, 0.005)")
    parser.add_argument(
        '--out', metavar='DIR',
        help='run folder, created with its parents; must not hold a run already (default: a '
             'new folder runs/YYYYmmdd-HHMMSS-NAME under the current directory, NAME the case '
             'or the parameter file)')
    parser.add_argument(
        '-v', '--verbose', action='store_true',
        help="print the processes' command lines and PIDs, and echo their output")
    return parser


def _priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f'{text!r} must be a whole number from 0 to 99')
    return value


# -- preparation (no ROS) -----------------------------------------------------------------


def _run_folder(args, name: str) -> str:
    """Return the run folder, created (with its parents) and checked writable and unused."""
    folder = args.out if args.out is not None else default_run_folder(name)
    if not folder:
        raise CommandError('--out: empty folder name')
    for used in (PARAMS_FILE, STATES_FILE, RECORDING_FILE):
        if os.path.isdir(folder) and os.path.lexists(os.path.join(folder, used)):
            raise CommandError(f'--out {folder}: holds a run already ({used}); choose a new '
                               'folder')
    # The folder is the parent of params.yaml: the shared check creates and tests it.
    prepare_output(os.path.join(folder, PARAMS_FILE), '--out')
    return folder


def _write_params(args, scenario, folder: str) -> str:
    path = os.path.join(folder, PARAMS_FILE)
    try:
        if args.params_file is not None:
            shutil.copyfile(args.params_file, path)
        else:
            with open(path, 'w', encoding='utf-8') as stream:
                stream.write(scenario.to_yaml())
    except OSError as error:
        raise CommandError(f'--out {folder}: cannot write {PARAMS_FILE}: '
                           f'{error.strerror or error}') from None
    return path


class Progress(ProgressLine):
    """The run's progress: simulation time reached, states received, steps per second."""

    def __init__(self, duration: float, stream=None):
        super().__init__(stream)
        self.duration = duration

    def text(self, monitor: Monitor, now: float) -> str:
        """Return the progress of ``monitor``'s states at wall time ``now``."""
        count = len(monitor.rows)
        t = monitor.rows[-1][0] if monitor.rows else 0.0
        rate = self.rate(now, count)
        return (f'progress: t = {t:.3f} s of {self.duration:g} s '
                f'({100.0 * t / self.duration:3.0f} %), {count} states, {rate:.0f} steps/s')

    def update(self, monitor: Monitor, force: bool = False) -> None:
        """Show the progress if its period has passed (or ``force``)."""
        now = self.due(force)
        if now is not None:
            self.show(self.text(monitor, now))


# -- results ------------------------------------------------------------------------------

def state_contact_spans(rows) -> List[Tuple[float, Optional[float]]]:
    """Return (start, end) of each run of states with fw != 0; end None if still in contact."""
    intervals = []
    start = None
    for row in rows:
        if row[5] != 0.0 and start is None:
            start = row[0]
        elif row[5] == 0.0 and start is not None:
            intervals.append((start, row[0]))
            start = None
    if start is not None:
        intervals.append((start, None))
    return intervals


def write_csv(path: str, rows) -> None:
    """Write ``rows`` with the header t,x1,v1,x2,v2,fw, every value exact (shortest repr)."""
    with open(path, 'w', encoding='utf-8', newline='') as stream:
        stream.write(','.join(CSV_HEADER) + '\n')
        for row in rows:
            stream.write(','.join(repr(float(value)) for value in row) + '\n')


def summary(monitor: Monitor, scenario, args) -> str:
    """Return the summary of a finished run printed by ``run``."""
    rows = monitor.rows
    lines = [
        f'scenario:       {scenario.name}',
        f'mode:           {args.mode} at {args.rate:g} Hz, duration {args.duration:g} s',
    ]
    count = f'states:         {len(rows)} received'
    if rows:
        count += f' (t = {rows[0][0]:.6g} .. {rows[-1][0]:.6g} s)'
    extras = [f'{number} {what}' for number, what in (
        (monitor.missing, 'missing'), (monitor.duplicates, 'duplicate(s) dropped'),
        (monitor.invalid, 'invalid')) if number]
    lines.append(count + (f'; {", ".join(extras)}' if extras else ''))
    if len(rows) > 1 and monitor.last_at > monitor.first_at:
        wall = monitor.last_at - monitor.first_at
        steps = (len(rows) - 1) / wall
        lines.append(f'achieved:       {steps:.0f} steps/s over {wall:.3g} s of wall time '
                     f'({(rows[-1][0] - rows[0][0]) / wall:.3g} x real time)')
    intervals = state_contact_spans(rows)
    if not intervals:
        lines.append('contact:        none (fw = 0 in every state)')
    else:
        last_start, last_end = intervals[-1]
        last = (f'ongoing at the end (since t = {last_start:.6g} s)' if last_end is None
                else f'last ended at t = {last_end:.6g} s')
        lines.append(f'contact:        {len(intervals)} interval(s) with fw != 0; first at '
                     f't = {intervals[0][0]:.6g} s; {last}')
    if rows:
        t, x1, v1, x2, v2, fw = rows[-1]
        lines.append(f"final state:    t = {t:.6g} s: x1 = {x1:.6g} m, x1' = {v1:.6g} m/s, "
                     f"x2 = {x2:.6g} m, x2' = {v2:.6g} m/s, fw = {fw:.6g} N")
    return '\n'.join(lines)


def _prog(args) -> str:
    return getattr(args, 'handler_prog', None) or f'impact-sim {NAME}'


# -- the verb -----------------------------------------------------------------------------

def run(args) -> int:
    """Carry out ``impact-sim run`` (see the module docstring) and return the exit code."""
    scenario = scenario_from_args(args)
    check_domain_id()
    # Every executable before anything is written or started: a wrong environment fails here.
    for executable in EXECUTABLES:
        find_executable(executable)
    folder = _run_folder(args, scenario.name)
    params_path = _write_params(args, scenario, folder)
    processes = loop_processes(args, scenario, os.path.abspath(params_path))
    print(f'run folder:     {folder}', file=sys.stderr, flush=True)

    failure = None
    completed = False
    with StopSignals() as signals:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        context = rclpy.Context()
        try:
            rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as error:  # rclpy's RCLError, e.g. a bad ROS environment variable
            raise CommandError(f'cannot initialize ROS: {error}') from None
        monitor = None
        children: List[Child] = []
        progress = None
        try:
            monitor = Monitor(context, args.rate)
            children = start_children(processes, folder, args.verbose)
            waited = wait_until_ready(monitor, processes, children, signals)
            resume_plant(monitor, children, signals)
            print(f'started:        {", ".join(child.name for child in children)} ready '
                  f'after {waited:.2f} s; loop running ({args.mode}, {args.rate:g} Hz)',
                  file=sys.stderr, flush=True)
            progress = Progress(args.duration)
            follow(monitor, children, signals, progress, args.duration, args.rate)
            completed = True
            progress.update(monitor, force=True)
        except Interrupted:
            pass
        except RunError as error:
            failure = str(error)
        finally:
            if progress is not None:
                progress.end()
            stop_children(children, signals, verbose=args.verbose)
            if monitor is not None:
                monitor.destroy()
            rclpy.try_shutdown(context=context)
        # A signal during the stop after a complete run does not spoil the result.
        interrupted = None if completed else signals.first

    rows = monitor.rows
    states_path = os.path.join(folder, STATES_FILE)
    wrote = False
    if rows or (failure is None and interrupted is None):
        try:
            write_csv(states_path, rows)
            wrote = True
        except OSError as error:
            raise CommandError(f'--out {folder}: cannot write {STATES_FILE}: '
                               f'{error.strerror or error}') from None
    if failure is not None or interrupted is not None:
        kept = (f'; wrote {states_path} ({len(rows)} states, up to t = {rows[-1][0]:.6g} s)'
                if wrote else '')
        if failure is not None:
            print(f'{_prog(args)}: error: {one_line(failure)}{kept}', file=sys.stderr)
            return 1
        reached = f'at t = {rows[-1][0]:.6g} s' if rows else 'before the first state'
        print(f'{_prog(args)}: interrupted by {signal.Signals(interrupted).name} {reached}'
              f'{kept}', file=sys.stderr)
        # 130 for SIGINT, as main returns on KeyboardInterrupt; 143 for SIGTERM.
        return 128 + int(interrupted)
    print(summary(monitor, scenario, args))
    print(f'wrote:          {states_path}', flush=True)
    return _analyze_recording(children, folder, args)


def _analyze_recording(children, folder: str, args) -> int:
    """
    Analyse the recording of a complete run as ``impact-sim analyze`` does; return 0 or 1.

    The summary goes to stdout, then the files written (the log, analysis.json and
    analysis.png). Any verdict (decrease, degraded, violated) gives 0; a recorder that failed
    or a log that cannot be analysed is an error (1).
    """
    log_path = os.path.join(folder, RECORDING_FILE)
    recorder = next((child for child in children if child.name == 'recorder'), None)
    if recorder is not None and recorder.popen.returncode != 0:
        print(f'{_prog(args)}: error: recorder {recorder.exit_text()}: {recorder.last_line()} '
              f'(see {recorder.log_path})', file=sys.stderr)
        return 1
    options = AnalyzeOptions(json=os.path.join(folder, ANALYSIS_JSON),
                             plot=os.path.join(folder, ANALYSIS_PLOT))
    print(f'wrote:          {log_path}', flush=True)
    try:
        analyze_log(log_path, options, _prog(args))
        return 0
    except CommandError as error:
        print(f'{_prog(args)}: error: analysis of {log_path}: {one_line(error)}',
              file=sys.stderr)
        return 1
