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
output-path checks. It imports no verb, so ``python -m impact_sim_ros.cli.main`` runs cleanly.
"""

import argparse
import datetime
import math
import os
import sys
import time
from typing import Optional

from impact_sim_ros.errors import CommandError, UsageError
from impact_sim_ros.model.scenario import CASES, load_scenario, preset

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


def prepare_output(path: str, option: str, suffix: str = None) -> str:
    """
    Check that ``path`` can be written and create its parent directories.

    Called before any long computation, so that a typo in an output path fails at once.

    Parameters
    ----------
    path : str
        Output file.
    option : str
        Option name for messages, e.g. ``'--out'``.
    suffix : str, optional
        Required file name ending, e.g. ``'.png'`` (case-insensitive).

    Returns
    -------
    str
        ``path`` unchanged.

    Raises
    ------
    CommandError
        If the suffix is wrong, the path is a directory, a parent cannot be created or the
        directory is not writable.

    """
    if not path:
        raise CommandError(f'{option}: empty file name')
    if suffix and not path.lower().endswith(suffix):
        raise CommandError(f'{option} {path}: the file name must end in {suffix}')
    if os.path.isdir(path):
        raise CommandError(f'{option} {path}: is a directory')
    directory = os.path.dirname(os.path.abspath(path))
    # makedirs would say 'File exists' for a regular file on the way; name the culprit.
    ancestor = directory
    while not os.path.lexists(ancestor) and os.path.dirname(ancestor) != ancestor:
        ancestor = os.path.dirname(ancestor)
    if os.path.lexists(ancestor) and not os.path.isdir(ancestor):
        raise CommandError(f'{option} {path}: {ancestor} is not a directory')
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as error:
        reason = error.strerror or str(error)
        raise CommandError(f'{option} {path}: cannot create directory {directory}: '
                           f'{reason}') from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise CommandError(f'{option} {path}: directory {directory} is not writable')
    return path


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


def read_log_file(path: str, read):
    """
    Call ``read()`` to read the log at ``path``; unusable input becomes a ``CommandError``.

    A malformed file must end in one line, never a traceback.
    """
    from impact_sim_ros.errors import LogError
    if not os.path.exists(path):
        raise CommandError(f'{path}: no such file')
    if os.path.isdir(path):
        raise CommandError(f'{path}: is a directory (give the .mcap file inside)')
    try:
        return read()
    except LogError as error:
        raise CommandError(error) from None
    except MemoryError:
        raise CommandError(f'{path}: out of memory while reading the log') from None
    except Exception as error:  # noqa: B902 - any failure of a malformed file is one line
        raise CommandError(f'{path}: cannot read the log: {type(error).__name__}: '
                           f'{error}') from None


# The RTPS port mapping (7400 + 250 domain + offsets) leaves 0..MAX_DOMAIN_ID.
MAX_DOMAIN_ID = 232


def check_domain_id() -> None:
    """Reject a ROS_DOMAIN_ID that DDS cannot use (Fast DDS ends the process on it)."""
    text = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_DOMAIN_ID:
        raise CommandError(f'ROS_DOMAIN_ID={text!r}: must be an integer from 0 to '
                           f'{MAX_DOMAIN_ID}')


def default_run_folder(name: str) -> str:
    """Return a new folder runs/YYYYmmdd-HHMMSS-NAME (with -2, -3, ... if it exists)."""
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    base = os.path.join('runs', f'{stamp}-{name}')
    folder, number = base, 1
    while os.path.lexists(folder):
        number += 1
        folder = f'{base}-{number}'
    return folder


# -- progress ----------------------------------------------------------------------------

TTY_PROGRESS_PERIOD = 0.2
LOG_PROGRESS_PERIOD = 1.0


class ProgressLine:
    """
    A progress line on ``stream`` (stderr): redrawn on a terminal, a line per second otherwise.

    A command calls ``due`` and, when it returns the time, ``rate`` and ``show``; ``end``
    closes a redrawn line.
    """

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.period = TTY_PROGRESS_PERIOD if self.tty else LOG_PROGRESS_PERIOD
        self.next_at = time.monotonic() + self.period
        self.window = (time.monotonic(), 0)
        self.drawn = False

    def due(self, force: bool = False) -> Optional[float]:
        """Return the time if the period has passed (or ``force``), else None."""
        now = time.monotonic()
        if not force and now < self.next_at:
            return None
        self.next_at = now + self.period
        return now

    def rate(self, now: float, count: int) -> float:
        """Return the items per second since the last call, ``count`` items in all at ``now``."""
        start, before = self.window
        self.window = (now, count)
        return (count - before) / max(now - start, 1e-9)

    def show(self, text: str) -> None:
        """Redraw the line with ``text`` on a terminal, else write it as a line."""
        if self.tty:
            self.stream.write('\r\x1b[K' + text)
            self.drawn = True
        else:
            self.stream.write(text + '\n')
        self.stream.flush()

    def end(self) -> None:
        """End the redrawn line, if any."""
        if self.drawn:
            self.stream.write('\n')
            self.stream.flush()
            self.drawn = False
