"""
Child processes: found as ``ros2 run`` finds them, started, watched and stopped. ROS-free.

The one home of process supervision for ``impact-sim run``, the tests (test/ros_helpers.py)
and the benchmarks. A ``Child`` is a subprocess whose output goes to a log file; it gets
SIGTERM should this process die without stopping it (Linux, ``die_with_parent``). Its stop is
SIGINT (a node's clean shutdown), then SIGKILL after a timeout or at once on an urgent request
(a second Ctrl-C); ``stop_children`` stops a run's children one by one in the reverse order of
their start, so that the recorder, started first, sees every message of the others.
"""

import collections
import ctypes
import math
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, Dict, Optional, Sequence

from impact_sim_ros.errors import CommandError, RunError
from impact_sim_ros.signals import StopSignals

PACKAGE = 'impact_sim_ros'
# The stderr lines a child keeps for its error message.
KEPT_LINES = 20
# Wall-clock limit of a child's stop after SIGINT [s].
STOP_TIMEOUT = 5.0
_PR_SET_PDEATHSIG = 1


def die_with_parent():
    """Return a ``preexec_fn`` giving the child SIGTERM when this process dies (Linux), or None."""
    if not sys.platform.startswith('linux'):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def setup():
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:
            # The parent died between fork and prctl: nobody would stop this child.
            os._exit(1)
    return setup


def find_executable(executable: str, package: str = PACKAGE) -> str:
    """
    Return the path of ``executable`` of ``package``, found as ``ros2 run`` finds it.

    That is the one executable file named ``executable`` under ``<prefix>/lib/<package>/``
    (sub-folders included, except those whose name starts with a dot), ``<prefix>`` being
    ``ament_index_python.packages.get_package_prefix(package)``.

    Raises
    ------
    CommandError
        If AMENT_PREFIX_PATH is not set, the package is not in the index, or it has no such
        executable (or more than one).

    """
    from ament_index_python.packages import get_package_prefix, PackageNotFoundError
    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        searched = os.environ.get('AMENT_PREFIX_PATH', '')
        raise CommandError(
            f'package {package!r} not found in AMENT_PREFIX_PATH={searched}: source the '
            'setup script of its install, or run `make venv` and set AMENT_PREFIX_PATH to '
            'the venv') from None
    except OSError:
        raise CommandError(
            f'cannot find the executables of package {package!r}: AMENT_PREFIX_PATH is not '
            'set (source the ROS and workspace setup scripts, or set it to the prefix the '
            'package is installed into, e.g. .venv)') from None
    base = os.path.join(prefix, 'lib', package)
    found = []
    for directory, subdirectories, names in os.walk(base):
        subdirectories[:] = sorted(name for name in subdirectories if not name.startswith('.'))
        for name in sorted(names):
            path = os.path.join(directory, name)
            if name == executable and os.access(path, os.X_OK):
                found.append(path)
    if not found:
        raise CommandError(f'no executable {executable!r} in package {package!r} '
                           f'(looked in {base})')
    if len(found) > 1:
        raise CommandError(f'several executables {executable!r} in package {package!r}: '
                           f'{", ".join(found)}')
    return found[0]


class Child:
    """
    A started process, its output (stdout and stderr) in the log file ``log_path``.

    Parameters
    ----------
    name : str
        For messages.
    command : sequence of str
        The program and its arguments.
    log_path : str
        The log file, appended to.
    env : dict, optional
        The environment (default: this process's, with PYTHONUNBUFFERED=1).
    tee : bool
        Read stderr in a thread: into the log, the last lines kept (``last_line``), and echoed
        on this process's stderr if ``verbose``.
    own_group : bool
        Start the process in a process group of its own: a Ctrl-C in the terminal then
        reaches only this process, which stops the child in its turn.
    session : bool
        Start it in a session of its own, and send the signals to its process group: for a
        launcher such as ``ros2 run``, which does not pass a signal on to the node it started.
    cwd : str, optional
        Its working directory (default: this process's).

    Raises
    ------
    RunError
        If the process cannot be started.

    """

    def __init__(self, name: str, command: Sequence[str], log_path: str, *,
                 env: Optional[Dict[str, str]] = None, tee: bool = False,
                 verbose: bool = False, own_group: bool = True, session: bool = False,
                 cwd: Optional[str] = None):
        self.name = name
        self.command = list(command)
        self.log_path = log_path
        self.verbose = verbose
        self.session = session
        self.interrupted = False
        self.lines = collections.deque(maxlen=KEPT_LINES)
        self.log_file = open(log_path, 'ab', buffering=0)
        group = {'start_new_session': True} if session else (
            {'process_group': 0} if own_group else {})
        try:
            self.popen = subprocess.Popen(
                self.command, stdin=subprocess.DEVNULL, stdout=self.log_file,
                stderr=subprocess.PIPE if tee else subprocess.STDOUT,
                env=env if env is not None else dict(os.environ, PYTHONUNBUFFERED='1'),
                cwd=cwd, preexec_fn=die_with_parent(), **group)
        except OSError as error:
            self.log_file.close()
            raise RunError(f'cannot start {self.name} ({self.command[0]}): '
                           f'{error.strerror or error}') from None
        self.pid = self.popen.pid
        self.reader = None
        if tee:
            self.reader = threading.Thread(target=self._read, name=f'{self.name}-stderr',
                                           daemon=True)
            self.reader.start()

    def _read(self):
        for raw in self.popen.stderr:
            self.log_file.write(raw)
            line = raw.decode('utf-8', 'replace').rstrip()
            if line.strip():
                self.lines.append(line)
                if self.verbose:
                    print(f'[{self.name}] {line}', file=sys.stderr, flush=True)

    def poll(self) -> Optional[int]:
        """Return the exit code, or None while the process runs."""
        return self.popen.poll()

    def signal(self, number: int) -> None:
        """Send ``number`` to the process, or to its process group if it leads a session."""
        if self.session:
            try:
                os.killpg(self.pid, number)
            except ProcessLookupError:
                pass  # the group is gone: the process has exited
        elif self.popen.poll() is None:
            self.popen.send_signal(number)

    def interrupt(self) -> None:
        """Send SIGINT, the node's clean shutdown, once (a second means "no waiting")."""
        if self.poll() is None and not self.interrupted:
            self.signal(signal.SIGINT)
            self.interrupted = True

    def stop(self, timeout: float = STOP_TIMEOUT,
             urgent: Optional[Callable[[], bool]] = None) -> int:
        """
        Stop the process: SIGINT, then SIGKILL after ``timeout`` s; return the exit code.

        ``urgent()``, polled while waiting, cuts the wait short when true.
        """
        if self.poll() is None:
            self.interrupt()
            deadline = time.monotonic() + timeout
            while self.poll() is None and time.monotonic() < deadline:
                if urgent is not None and urgent():
                    break
                try:
                    self.popen.wait(timeout=0.05)
                except subprocess.TimeoutExpired:
                    pass
            if self.poll() is None:
                print(f'{self.name} (pid {self.pid}) did not stop after SIGINT: killing it',
                      file=sys.stderr, flush=True)
                self.signal(signal.SIGKILL)
                self.popen.wait()
        return self.popen.returncode

    def output(self, last: Optional[int] = None) -> str:
        """Return the log (its last ``last`` characters if given), '' if it cannot be read."""
        if self.reader is not None and self.poll() is not None:
            self.reader.join(timeout=2.0)
        try:
            with open(self.log_path, 'rb') as stream:
                text = stream.read().decode(errors='replace')
        except OSError:
            return ''
        return text if last is None else text[-last:]

    def last_line(self) -> str:
        """Return the process's last non-empty line of stderr, once all of it is read."""
        if self.reader is None:
            lines = [line for line in self.output().splitlines() if line.strip()]
            return lines[-1].strip() if lines else '(no output)'
        self.reader.join(timeout=2.0)
        return self.lines[-1].strip() if self.lines else '(no output)'

    def exit_text(self) -> str:
        """Describe how the process ended, e.g. 'exited with code 1'."""
        code = self.popen.returncode
        if code is not None and code < 0:
            try:
                return f'was killed by {signal.Signals(-code).name}'
            except ValueError:
                return f'was killed by signal {-code}'
        return f'exited with code {code}'

    def close(self):
        """Release the pipe and the log file (after the process has ended)."""
        if self.reader is not None:
            self.reader.join(timeout=2.0)
        if self.popen.stderr is not None:
            self.popen.stderr.close()
        self.log_file.close()


def stop_children(children: Sequence[Child], signals: Optional[StopSignals] = None,
                  timeout: float = STOP_TIMEOUT, verbose: bool = False) -> Dict[str, int]:
    """
    Stop each child in the reverse start order (``Child.stop``); return the exit codes by name.

    A signal more than those ``signals`` had when the stop began (at least two in all: a
    second Ctrl-C, or SIGTERM) cuts every wait short. The children are closed afterwards.
    """
    already = len(signals.received) if signals is not None else 0

    def urgent() -> bool:
        return signals is not None and len(signals.received) > max(already, 1)

    codes = {}
    for child in reversed(children):
        codes[child.name] = child.stop(timeout, urgent)
        if verbose:
            print(f'{child.name} (pid {child.pid}) {child.exit_text()}', file=sys.stderr,
                  flush=True)
    for child in children:
        child.close()
    return codes


def check_alive(children: Sequence[Child]) -> None:
    """Raise ``RunError`` naming the first child that has exited, with its last line."""
    for child in children:
        if child.poll() is not None:
            raise RunError(f'{child.name} {child.exit_text()} before the end of the run: '
                           f'{child.last_line()} (see {child.log_path})')


def cpu_seconds(pid: Optional[int]) -> float:
    """Return the CPU time (user + system, all threads) of process ``pid`` [s], or nan."""
    if pid is None:
        return math.nan
    try:
        with open(f'/proc/{pid}/stat') as stream:
            fields = stream.read().rsplit(')', 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
