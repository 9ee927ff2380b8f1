"""
Command-line front end ``impact-sim``; only the verbs that start nodes (``run``) load rclpy.

Each verb lives in its own module ``impact_sim_ros.cli.<verb>`` exposing

``add_parser(subparsers) -> argparse.ArgumentParser``
    Add the verb's sub-parser (``subparsers.add_parser(...)``) and return it.
``run(args) -> int``
    Carry out the verb and return the exit code; raise ``CommandError`` for a bad argument
    value or file, which ``main`` prints as one line ``impact-sim <verb>: error: ...`` and turns
    into exit code 2 (as argparse does for its own errors).

This package module holds what the verbs share: the error type, argument types with units and
the scenario choice (the output-path and log checks, ``impact_sim_ros.orchestration.inputs``,
are named here for the verbs). It imports no verb, so ``python -m impact_sim_ros.cli.main`` runs
cleanly.
"""

import argparse
import math
from typing import Callable, Optional

from impact_sim_ros.errors import CommandError, UsageError
from impact_sim_ros.model.scenario import CASES, load_scenario, preset
from impact_sim_ros.orchestration.inputs import (  # noqa: F401 - the verbs' shared checks
    default_run_folder, prepare_output, prepare_outputs, read_log_file)

# argparse's exit code for a usage error; file and value errors use it too.
USAGE_ERROR = 2


class ArgumentParser(argparse.ArgumentParser):
    """
    An ``argparse.ArgumentParser`` whose errors raise ``UsageError``.

    argparse prints the usage block and exits from inside ``parse_args``; ``main`` wants one
    error line on stderr and to return the exit code, so that it can be called in-process.
    """

    def error(self, message):
        raise UsageError(self.prog, message)


def _real(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None


def positive_float(unit: str):
    """
    Return an argparse type accepting a finite number > 0; errors name the unit.

    Parameters
    ----------
    unit : str
        Unit for the error message, e.g. ``'s'`` or ``'Hz'``.

    Returns
    -------
    callable
        ``str -> float``, raising ``argparse.ArgumentTypeError``.

    """
    def convert(text: str) -> float:
        value = _real(text)
        # float() accepts 'nan' and 'inf'; neither is a duration or a rate.
        if not (math.isfinite(value) and value > 0.0):
            raise argparse.ArgumentTypeError(
                f'must be a finite number > 0 [{unit}], got {text!r}')
        return value
    convert.__name__ = f'number [{unit}]'
    return convert


def delay_ticks(highest: Optional[int] = None):
    """
    Return an argparse type accepting a loop delay: a whole number of ticks >= 0.

    Parameters
    ----------
    highest : int or None
        The largest delay accepted (the lockstep plant's ``contract.MAX_DELAY_TICKS``); None:
        no bound (the offline loop).

    Returns
    -------
    callable
        ``str -> int``, raising ``argparse.ArgumentTypeError`` with the rule.

    """
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = -1
        if value < 0 or (highest is not None and value > highest):
            rule = '>= 0' if highest is None else f'from 0 to {highest}'
            raise argparse.ArgumentTypeError(f'must be a whole number of ticks {rule}, got '
                                             f'{text!r}')
        return value
    convert.__name__ = 'number of ticks'
    return convert


def add_scenario_arguments(parser: argparse.ArgumentParser, params_file_note: str = '') -> None:
    """Add the required choice ``--case N | --params-file FILE`` (see ``scenario_from_args``)."""
    source = parser.add_argument_group('scenario (exactly one)')
    choice = source.add_mutually_exclusive_group(required=True)
    choice.add_argument(
        '--case', type=int, choices=CASES, metavar='N',
        help=f'Table 1 case of the paper, one of {", ".join(map(str, CASES))}, starting at rest '
             'with x1(0) = -0.1 m')
    choice.add_argument(
        '--params-file', metavar='FILE',
        help='ROS 2 parameter file (YAML) with sections plant and controller, as in '
             'config/caseN.yaml' + params_file_note)


def scenario_from_args(args):
    """Return the scenario ``add_scenario_arguments`` chose; a bad one is a ``CommandError``."""
    if args.case is not None:
        try:
            return preset(args.case)
        except ValueError as error:
            raise CommandError(f'--case: {error}') from None
    return load_scenario_file(args.params_file)


def load_scenario_file(path: str):
    """Load a ROS 2 parameter file as a scenario; a bad file is a ``CommandError``."""
    try:
        return load_scenario(path)
    except UnicodeDecodeError:
        raise CommandError(f'{path}: not a UTF-8 text file') from None
    except ValueError as error:
        raise CommandError(error) from None


def write_file(option: str, path: str, write: Callable[[str], object]) -> str:
    """
    Write ``path`` with ``write(path)`` and return the path.

    An ``OSError`` becomes a ``CommandError`` that names the option and the file.
    """
    try:
        write(path)
    except OSError as error:
        raise CommandError(f'{option} {path}: {error.strerror or error}') from None
    return path
