"""
``impact-sim run``: the ROS 2 closed loop, recorded: recorder, plant, controller as processes.

The arguments, the start and stop sequences and the run folder's files are described in
``impact_sim_ros.orchestration.run``.
"""

import argparse
import os
import signal
import sys
from typing import List

from impact_sim_ros.cli import add_scenario_arguments, positive_float, scenario_from_args
from impact_sim_ros.cli.analyze import analyze_log, AnalyzeOptions
from impact_sim_ros.errors import CommandError, one_line, RunError
from impact_sim_ros.orchestration.closed_loop import (
    follow, Interrupted, loop_processes, RECORDING_FILE, resume_plant, start_children,
    wait_until_ready)
from impact_sim_ros.orchestration.inputs import check_domain_id
from impact_sim_ros.orchestration.processes import Child, find_executable, stop_children
from impact_sim_ros.orchestration.run import (
    _run_folder, _write_params, ANALYSIS_JSON, ANALYSIS_PLOT, EXECUTABLES, Progress,
    STATES_FILE, summary, write_csv)
from impact_sim_ros.ros.monitor import Monitor
from impact_sim_ros.signals import StopSignals

NAME = 'run'
MODES = ('lockstep', 'realtime')
DEFAULT_DURATION = 20.0
DEFAULT_RATE = 1000.0
DEFAULT_MODE = 'lockstep'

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
