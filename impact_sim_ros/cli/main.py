"""
Entry point of ``impact-sim``: argument parsing and dispatch to the verb modules.

``main(argv)`` returns the exit code (the console script passes it to ``sys.exit``): 0 on
success, 2 for a usage, value or file error (one line on stderr, no traceback), 130 when
interrupted, 1 when stdout was closed before the summary was printed.
"""

import argparse
import importlib.metadata
import os
import sys
from typing import List, Optional

from impact_sim_ros.cli import (
    analyze, ArgumentParser, replay, reproduce, run, simulate, sweep, USAGE_ERROR)
from impact_sim_ros.errors import ImpactSimError, one_line, UsageError

PROG = 'impact-sim'
# One module per verb (see impact_sim_ros.cli); `impact-sim --help` lists them in this order.
COMMANDS = (simulate, run, analyze, replay, sweep, reproduce)

DESCRIPTION = """\
Simulation and control of a robot manipulator striking a deformable wall (Shoji, Inaba,
Fukuda 1992), offline or as ROS 2 nodes: manipulator and wall are mass-spring-dampers on one
line, in contact through a Hertz force with an energy-loss term, under the nonlinear impact
control law of the paper.
Units are SI throughout (m, s, kg, N, Hz)."""

EPILOG = """\
examples:
  impact-sim simulate --case 3 --plot runs/case3.png
  impact-sim simulate --params-file config/case5.yaml --duration 5 --out runs/case5.csv
  impact-sim simulate --case 4 --control sampled --sample-rate 200
  impact-sim run --case 3 --mode lockstep --duration 5 --out runs/case3-ros
  impact-sim run --params-file config/case5.yaml --mode realtime
  impact-sim analyze recording.mcap --json runs/analysis.json --plot runs/analysis.png
  impact-sim replay recording.mcap --topics /plant/state --fast --pace-topic /controller/command
  impact-sim sweep --case 3 --grid Kv=0:6:13 --grid p=0:1:11 --duration 20 --out runs/kv-p
  impact-sim reproduce --out runs/paper

Run 'impact-sim COMMAND --help' for the options of a command."""


def version() -> str:
    """Return the installed package's version, 'unknown' when run from an uninstalled tree."""
    try:
        return importlib.metadata.version('impact_sim_ros')
    except importlib.metadata.PackageNotFoundError:
        return 'unknown'


class _RawFormatter(argparse.RawDescriptionHelpFormatter):
    """Keep the description's and epilog's line breaks (the examples are laid out by hand)."""


def build_parser() -> ArgumentParser:
    """Return the ``impact-sim`` parser with one sub-parser per module in ``COMMANDS``."""
    parser = ArgumentParser(
        prog=PROG, description=DESCRIPTION, epilog=EPILOG,
        formatter_class=_RawFormatter)
    parser.add_argument('--version', action='version', version=f'%(prog)s {version()}')
    subparsers = parser.add_subparsers(
        title='commands', dest='command', metavar='COMMAND', required=True)
    for module in COMMANDS:
        subparser = module.add_parser(subparsers)
        subparser.set_defaults(handler=module.run, handler_prog=subparser.prog)
    return parser


def _fail(prog: str, message) -> int:
    print(f'{prog}: error: {one_line(message)}', file=sys.stderr)
    return USAGE_ERROR


def default_ament_prefix(environ: Optional[dict] = None, prefix: Optional[str] = None) -> None:
    """
    Add the interpreter's prefix to ``AMENT_PREFIX_PATH`` when the package is indexed there.

    An activated venv made by ``make venv`` holds the package's ament index entry and its
    executables, but the shell does not name it in ``AMENT_PREFIX_PATH``, which is what
    ``ros2 run`` (and ``impact-sim run``, to find the executables it starts) searches. A prefix
    already listed, or one without the entry, changes nothing; the node processes inherit it.
    ``environ`` and ``prefix`` default to ``os.environ`` and ``sys.prefix``.
    """
    environ = os.environ if environ is None else environ
    prefix = sys.prefix if prefix is None else prefix
    marker = os.path.join(prefix, 'share', 'ament_index', 'resource_index', 'packages',
                          'impact_sim_ros')
    listed = [entry for entry in environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if entry]
    if not os.path.isfile(marker) or any(os.path.realpath(entry) == os.path.realpath(prefix)
                                         for entry in listed):
        return
    environ['AMENT_PREFIX_PATH'] = os.pathsep.join([prefix, *listed])


def main(argv: Optional[List[str]] = None) -> int:
    """
    Run ``impact-sim`` with ``argv`` (default ``sys.argv[1:]``) and return the exit code.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name.

    Returns
    -------
    int
        0 on success, 2 on a usage, value or file error, 130 on Ctrl-C, 1 when stdout was
        closed early.

    """
    default_ament_prefix()
    parser = build_parser()
    try:
        # Not parse_args: it would blame unknown options on 'impact-sim', not on the verb.
        args, unknown = parser.parse_known_args(argv)
        if unknown:
            raise UsageError(args.handler_prog, f'unrecognized arguments: {" ".join(unknown)}')
    except UsageError as error:
        return _fail(error.prog, f"{error.message} (see '{error.prog} --help')")
    except SystemExit as stop:
        # --help and --version exit from inside argparse; hand their code back instead.
        return stop.code if isinstance(stop.code, int) else 0
    try:
        return args.handler(args)
    except ImpactSimError as error:
        # Bad input of any layer (a parameter, a log, a cluster): one line, exit 2.
        return _fail(args.handler_prog, error)
    except KeyboardInterrupt:
        print(f'{args.handler_prog}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (`| head`): as the Python docs advise, point stdout
        # at devnull so that the interpreter's final flush does not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1


if __name__ == '__main__':
    sys.exit(main())
