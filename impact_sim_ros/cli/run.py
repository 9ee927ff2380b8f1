"""
``impact-sim run``: the ROS 2 closed loop, recorded: recorder, plant, controller as processes.

The arguments, the start and stop sequences and the run folder's files are described in
``impact_sim_ros.orchestration.run``.
"""

import argparse
import os
import signal
import sys

from impact_sim_ros.cli import (
    add_scenario_arguments, delay_ticks, positive_float, scenario_from_args)
from impact_sim_ros.cli.analyze import analyze_log, AnalyzeOptions
from impact_sim_ros.contract import MAX_DELAY_TICKS
from impact_sim_ros.errors import CommandError, one_line, ParameterError
from impact_sim_ros.orchestration.run import (
    ANALYSIS_JSON, ANALYSIS_PLOT, run_closed_loop, RunOptions, RunResult, summary, ViewOptions)
from impact_sim_ros.ros.bridge_channels import (
    check_host, check_port, DEFAULT_HOST, DEFAULT_PORT)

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
(recorder.log, plant.log, controller.log). --view also starts the live view: the Foxglove
bridge ('ros2 run impact_sim_ros bridge'), whose URL it prints (ws://localhost:8765 by
default) for Foxglove to open while the loop runs. Needs AMENT_PREFIX_PATH to name the prefix
the package is installed into; ROS_DOMAIN_ID and the other ROS variables apply as usual."""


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
        '--delay', type=delay_ticks(MAX_DELAY_TICKS), default=0, metavar='D',
        help=f'lockstep: the loop delay d [ticks], 0 to {MAX_DELAY_TICKS}: the plant holds over '
             'tick k the command answering the state of tick k - d, f = 0 while k < d (its '
             'delay_ticks), and the controller answers every state; the run is the offline '
             "loop of 'impact-sim simulate --control sampled --delay D' (default 0)")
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
        '--scene', action='store_true',
        help='also run the scene node and record its /plant/markers and /plant/energy, so '
             'that the recording opens in Foxglove with config/foxglove_layout.json')
    parser.add_argument(
        '--view', action='store_true',
        help='also start the live view: the scene node (as --scene) and the Foxglove '
             "WebSocket bridge, which serves the loop's topics (raw CDR with their ros2msg "
             'schemas) to a client such as Foxglove; prints the URL to open (default '
             'ws://localhost:8765)')
    parser.add_argument(
        '--view-host', type=_host, default=None, metavar='HOST',
        help=f'--view: the address the bridge binds (default {DEFAULT_HOST}: this machine '
             'only; 0.0.0.0: every interface, reachable from the network)')
    parser.add_argument(
        '--view-port', type=_port, default=None, metavar='PORT',
        help=f'--view: the TCP port of the bridge, 1-65535 (default {DEFAULT_PORT})')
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


def _host(text: str) -> str:
    try:
        return check_host(text, '')
    except ParameterError:
        raise argparse.ArgumentTypeError(
            f'{text!r} must be a host name or an IP address (e.g. 127.0.0.1, localhost, '
            '0.0.0.0), without spaces') from None


def _port(text: str) -> int:
    try:
        return check_port(int(text), '', lowest=1)
    except (ValueError, ParameterError):
        raise argparse.ArgumentTypeError(
            f'{text!r} must be a whole number from 1 to 65535') from None


def _prog(args) -> str:
    return getattr(args, 'handler_prog', None) or f'impact-sim {NAME}'


# -- the verb -----------------------------------------------------------------------------

def view_options(args):
    """Return the ``ViewOptions`` of ``--view`` (None without it); raise on a stray option."""
    if not args.view:
        given = [option for option, value in (('--view-host', args.view_host),
                                              ('--view-port', args.view_port))
                 if value is not None]
        if given:
            raise CommandError(f'{" and ".join(given)}: only with --view (the live view)')
        return None
    defaults = ViewOptions()
    return ViewOptions(host=args.view_host if args.view_host is not None else defaults.host,
                       port=args.view_port if args.view_port is not None else defaults.port)


def run_options(args) -> RunOptions:
    """Return the options of the run that the parsed arguments ``args`` ask for."""
    if args.delay and args.mode != 'lockstep':
        raise CommandError(f'--delay {args.delay}: only with --mode lockstep (a realtime '
                           "loop's delay is measured, not set)")
    return RunOptions(
        scenario=scenario_from_args(args), params_file=args.params_file, out=args.out,
        duration=args.duration, mode=args.mode, rate=args.rate, delay=args.delay,
        realtime_priority=args.realtime_priority, max_command_delay=args.max_command_delay,
        verbose=args.verbose, scene=args.scene, view=view_options(args))


def run(args) -> int:
    """Carry out ``impact-sim run`` (see ``impact_sim_ros.orchestration.run``); return the code."""
    options = run_options(args)
    result = run_closed_loop(options)
    return _report(result, options, _prog(args))


def _report(result: RunResult, options: RunOptions, prog: str) -> int:
    """Print how the run ended and return the exit code; analyse the log of a complete run."""
    rows = result.monitor.rows
    if not result.complete:
        kept = (f'; wrote {result.states_path} ({len(rows)} states, up to t = '
                f'{rows[-1][0]:.6g} s)' if result.states_path is not None else '')
        if result.failure is not None:
            print(f'{prog}: error: {one_line(result.failure)}{kept}', file=sys.stderr)
            return 1
        reached = f'at t = {rows[-1][0]:.6g} s' if rows else 'before the first state'
        print(f'{prog}: interrupted by {signal.Signals(result.interrupted).name} {reached}'
              f'{kept}', file=sys.stderr)
        # 130 for SIGINT, as main returns on KeyboardInterrupt; 143 for SIGTERM.
        return 128 + int(result.interrupted)
    print(summary(result.monitor, options.scenario, options))
    print(f'wrote:          {result.states_path}', flush=True)
    return _analyze_recording(result, prog)


def _analyze_recording(result: RunResult, prog: str) -> int:
    """
    Analyse the recording of a complete run as ``impact-sim analyze`` does; return 0 or 1.

    The summary goes to stdout, then the files written (the log, analysis.json and
    analysis.png). Any verdict (decrease, degraded, violated) gives 0; a recorder that failed
    or a log that cannot be analysed is an error (1).
    """
    recorder = result.recorder
    if recorder is not None and recorder.popen.returncode != 0:
        print(f'{prog}: error: recorder {recorder.exit_text()}: {recorder.last_line()} '
              f'(see {recorder.log_path})', file=sys.stderr)
        return 1
    options = AnalyzeOptions(json=os.path.join(result.folder, ANALYSIS_JSON),
                             plot=os.path.join(result.folder, ANALYSIS_PLOT))
    print(f'wrote:          {result.log_path}', flush=True)
    try:
        analyze_log(result.log_path, options, prog)
        return 0
    except CommandError as error:
        print(f'{prog}: error: analysis of {result.log_path}: {one_line(error)}',
              file=sys.stderr)
        return 1
