"""
The child processes of a run: found as ``ros2 run`` finds them, started, watched and stopped.

ROS-free: a child is a subprocess whose output goes to a log file; it gets SIGTERM should this
process die without stopping it (Linux, ``die_with_parent``).
"""

import collections
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from typing import List, Optional, TYPE_CHECKING

from impact_sim_ros.errors import CommandError, RunError
from impact_sim_ros.orchestration.signals import Signals

if TYPE_CHECKING:  # the process specs import this module
    from impact_sim_ros.orchestration.closed_loop import Process

PACKAGE = 'impact_sim_ros'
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
    """A started process: its output goes to ``<folder>/<name>.log``, the last lines kept."""

    def __init__(self, process: 'Process', command: List[str], folder: str, verbose: bool):
        self.name = process.name
        self.command = command
        self.verbose = verbose
        self.lines = collections.deque(maxlen=20)
        self.log_path = os.path.join(folder, f'{process.name}.log')
        self.log = open(self.log_path, 'ab', buffering=0)
        environment = dict(os.environ, PYTHONUNBUFFERED='1')
        try:
            self.popen = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.PIPE,
                env=environment, process_group=0, preexec_fn=die_with_parent())
        except OSError as error:
            self.log.close()
            raise RunError(f'cannot start {self.name} ({command[0]}): '
                           f'{error.strerror or error}') from None
        self.pid = self.popen.pid
        self.reader = threading.Thread(target=self._read, name=f'{self.name}-stderr',
                                       daemon=True)
        self.reader.start()

    def _read(self):
        for raw in self.popen.stderr:
            self.log.write(raw)
            line = raw.decode('utf-8', 'replace').rstrip()
            if line.strip():
                self.lines.append(line)
                if self.verbose:
                    print(f'[{self.name}] {line}', file=sys.stderr, flush=True)

    def poll(self) -> Optional[int]:
        """Return the exit code, or None while the process runs."""
        return self.popen.poll()

    def last_line(self) -> str:
        """Return the process's last non-empty line of stderr, once all of it is read."""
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
        self.reader.join(timeout=2.0)
        if self.popen.stderr is not None:
            self.popen.stderr.close()
        self.log.close()


def start_children(processes: List['Process'], folder: str, verbose: bool) -> List[Child]:
    children = []
    try:
        for process in processes:
            command = [find_executable(process.executable), *process.ros_arguments]
            child = Child(process, command, folder, verbose)
            children.append(child)
            if verbose:
                print(f'started {process.name} (pid {child.pid}): {" ".join(command)}',
                      file=sys.stderr, flush=True)
    except BaseException:
        stop_children(children, None, verbose)
        raise
    return children


def stop_children(children: List[Child], signals: Optional[Signals], verbose: bool) -> None:
    """SIGINT each child in the reverse start order, wait STOP_TIMEOUT s, then SIGKILL."""
    urgent = len(signals.received) if signals is not None else 0
    for child in reversed(children):
        if child.poll() is None:
            child.popen.send_signal(signal.SIGINT)
            deadline = time.monotonic() + STOP_TIMEOUT
            while child.poll() is None and time.monotonic() < deadline:
                # A second Ctrl-C (or SIGTERM) while stopping: no more waiting.
                if signals is not None and len(signals.received) > max(urgent, 1):
                    break
                try:
                    child.popen.wait(timeout=0.05)
                except subprocess.TimeoutExpired:
                    pass
            if child.poll() is None:
                print(f'{child.name} (pid {child.pid}) did not stop after SIGINT: killing it',
                      file=sys.stderr, flush=True)
                child.popen.kill()
                child.popen.wait()
        if verbose:
            print(f'{child.name} (pid {child.pid}) {child.exit_text()}', file=sys.stderr,
                  flush=True)
    for child in children:
        child.close()


def check_alive(children: List[Child]) -> None:
    for child in children:
        if child.poll() is not None:
            raise RunError(f'{child.name} {child.exit_text()} before the end of the run: '
                           f'{child.last_line()} (see {child.log_path})')
