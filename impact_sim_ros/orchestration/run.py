"""
The run of ``impact-sim run``: the ROS 2 closed loop, recorded, as three processes (and the view).

The processes are the executables that ``ros2 run impact_sim_ros <exe>`` starts, found the
same way: ``<prefix>/lib/impact_sim_ros/<exe>``, the prefix from the ament index (so
AMENT_PREFIX_PATH must name the install or venv prefix). ``run_closed_loop`` makes this process
an rclpy node too (``Monitor``): it receives ``/plant/state``, shows the progress, and stops the
processes when the plant has reached ``duration``. rclpy is imported only when a run starts, so
that ``impact-sim simulate`` stays free of ROS. The ROS environment (ROS_DOMAIN_ID,
ROS_AUTOMATIC_DISCOVERY_RANGE, RMW_IMPLEMENTATION, ...) is passed on unchanged.

Start sequence (``impact_sim_ros.orchestration``: ``start_children``, ``wait_until_ready``):

1. The run folder gets ``params.yaml``, the only parameter file the processes read.
2. This node subscribes to ``/plant/state`` before any state exists.
3. The processes of ``loop_processes`` start in that order: the recorder (writing
   ``recording.mcap`` into the run folder), with ``scene`` (``--scene``, or ``--view``) the
   scene node, whose topics the recorder records too, the plant, the controller. The plant
   starts paused
   (``start_paused:=true``) and, in lockstep, with ``min_subscribers`` = every
   ``/plant/state`` subscriber of the run, this node and the recorder included. With a
   ``delay`` (``--delay``, lockstep) the plant gets it as ``delay_ticks`` and the controller
   ``answer_every_state:=true``: the plant runs that many states ahead and needs every
   answer, in order. With ``view``
   (``--view``) the live view's processes (``view_processes``: the Foxglove bridge) start
   after them.
4. Ready: every process is alive, the endpoints each one lists in ``ready`` are in the ROS
   graph (see ``missing_endpoints``, ``impact_sim_ros.orchestration.closed_loop``), this node's
   subscription is matched to the plant, ``/plant/pause`` is served, and no second plant or
   controller is in the domain. The recorder creates its ``/diagnostics`` publisher only once
   it has stored the plant's and the controller's parameters and its subscriptions have matched
   their publishers (see ``impact_sim_ros.ros.recorder_node``); the plant's and the
   controller's ``/diagnostics`` publishers are listed too, so that one whose node name is not
   known yet cannot stand in for the recorder's.
   The bridge is ready once its WebSocket server listens (its ``/diagnostics`` publisher);
   its URL is then printed (``view:``).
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

import os
import shutil
import sys
from typing import List, NamedTuple, Optional, Tuple

from impact_sim_ros.errors import CommandError, RunError
from impact_sim_ros.model.scenario import Scenario
from impact_sim_ros.orchestration.closed_loop import (
    follow, Interrupted, loop_processes, RECORDING_FILE, resume_plant, start_children,
    view_processes, wait_until_ready)
from impact_sim_ros.orchestration.inputs import (
    check_domain_id, check_view_address, default_run_folder, prepare_output)
from impact_sim_ros.orchestration.processes import Child, find_executable, stop_children
from impact_sim_ros.orchestration.progress import ProgressLine
from impact_sim_ros.ros.bridge_channels import DEFAULT_HOST, DEFAULT_PORT, view_url
from impact_sim_ros.ros.monitor import Monitor
from impact_sim_ros.signals import StopSignals

PARAMS_FILE = 'params.yaml'
STATES_FILE = 'states.csv'
ANALYSIS_JSON = 'analysis.json'
ANALYSIS_PLOT = 'analysis.png'
EXECUTABLES = ('recorder', 'plant', 'controller')
# That of --scene (closed_loop.loop_processes starts it: the recorder records its topics).
SCENE_EXECUTABLES = ('scene',)
# Those of --view (closed_loop.view_processes starts them), beside the scene.
VIEW_EXECUTABLES = ('bridge',)
CSV_HEADER = ('t', 'x1', 'v1', 'x2', 'v2', 'fw')


class ViewOptions(NamedTuple):
    """
    The live view of a run (``impact-sim run --view``): where its WebSocket server listens.

    Attributes
    ----------
    host : str
        The address the bridge binds (default 127.0.0.1: this machine only).
    port : int
        Its TCP port (default 8765).

    """

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    @property
    def url(self) -> str:
        """Return the URL a viewer on this machine opens (``ws://localhost:8765``)."""
        return view_url(self.host, self.port)


class RunOptions(NamedTuple):
    """
    Everything that decides a run (the arguments of ``impact-sim run``).

    Attributes
    ----------
    scenario : Scenario
        The plant and the gains.
    params_file : str or None
        The parameter file the scenario came from, copied into the run folder as it is; None:
        the scenario is written there.
    out : str or None
        The run folder; None: a new folder ``runs/YYYYmmdd-HHMMSS-NAME``.
    duration, rate : float
        Simulated time [s] and the plant's tick rate [Hz].
    mode : str
        ``'lockstep'`` or ``'realtime'``.
    delay : int
        Lockstep: the loop delay d [ticks], the plant's ``delay_ticks`` (the controller then
        answers every state); 0: plain lockstep.
    realtime_priority : int
        SCHED_FIFO priority of the loop threads, 0 for normal scheduling.
    max_command_delay : float or None
        The plant's freshness limit [s]; None: the plant parameter's default.
    verbose : bool
        Print the processes' command lines and PIDs and echo their output.
    scene : bool
        Also run the scene node and record its ``/plant/markers`` and ``/plant/energy``.
    view : ViewOptions or None
        Start the live view's processes (the Foxglove bridge) beside the loop, and the scene
        node as ``scene`` does; None: none.

    """

    scenario: Scenario
    params_file: Optional[str]
    out: Optional[str]
    duration: float
    mode: str
    rate: float
    delay: int = 0
    realtime_priority: int = 0
    max_command_delay: Optional[float] = None
    verbose: bool = False
    scene: bool = False
    view: Optional[ViewOptions] = None


class RunResult(NamedTuple):
    """
    How a run ended, and what it left in its folder.

    Attributes
    ----------
    folder : str
        The run folder.
    monitor : Monitor
        This process's node (destroyed): the states it received and their counts.
    states_path : str or None
        ``states.csv``, None if it was not written (a failed run without a state).
    failure : str or None
        Why the run failed (a process died, a wait timed out), None otherwise.
    interrupted : int or None
        The signal that stopped the run before its end, None otherwise.
    recorder : Child or None
        The recorder's process, stopped.

    """

    folder: str
    monitor: Monitor
    states_path: Optional[str]
    failure: Optional[str]
    interrupted: Optional[int]
    recorder: Optional[Child]

    @property
    def complete(self) -> bool:
        """Return whether the plant reached the duration (and no process failed)."""
        return self.failure is None and self.interrupted is None

    @property
    def log_path(self) -> str:
        """Return the path of the recording."""
        return os.path.join(self.folder, RECORDING_FILE)


# -- preparation (no ROS) -----------------------------------------------------------------


def _run_folder(options: RunOptions, name: str) -> str:
    """Return the run folder, created (with its parents) and checked writable and unused."""
    folder = options.out if options.out is not None else default_run_folder(name)
    if not folder:
        raise CommandError('--out: empty folder name')
    for used in (PARAMS_FILE, STATES_FILE, RECORDING_FILE):
        if os.path.isdir(folder) and os.path.lexists(os.path.join(folder, used)):
            raise CommandError(f'--out {folder}: holds a run already ({used}); choose a new '
                               'folder')
    # The folder is the parent of params.yaml: the shared check creates and tests it.
    prepare_output(os.path.join(folder, PARAMS_FILE), '--out')
    return folder


def _write_params(options: RunOptions, scenario, folder: str) -> str:
    path = os.path.join(folder, PARAMS_FILE)
    try:
        if options.params_file is not None:
            shutil.copyfile(options.params_file, path)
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


def summary(monitor: Monitor, scenario, options: RunOptions) -> str:
    """Return the summary of a complete run, ``options`` its ``RunOptions``."""
    rows = monitor.rows
    lines = [
        f'scenario:       {scenario.name}',
        f'mode:           {options.mode} at {options.rate:g} Hz'
        f'{f", delay {options.delay} ticks" if options.delay else ""}, '
        f'duration {options.duration:g} s',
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


# -- the run ------------------------------------------------------------------------------

def run_closed_loop(options: RunOptions) -> RunResult:
    """
    Run the closed loop as the module docstring describes; return how it ended.

    The run folder's name and the start are written to stderr, and the progress while the
    loop runs; what the result shows is the caller's to print.

    Raises
    ------
    CommandError
        For a ROS_DOMAIN_ID, an executable, a run folder or a file that cannot be used,
        before any process starts (or, for ``states.csv``, after they stopped).

    """
    check_domain_id()
    view = options.view
    if view is not None:
        check_view_address(view.host, view.port)
        # The view shows the scene: its node runs, and the recorder records its topics.
        options = options._replace(scene=True)
    # Every executable before anything is written or started: a wrong environment fails here.
    for executable in EXECUTABLES + (SCENE_EXECUTABLES if options.scene else ()) + (
            VIEW_EXECUTABLES if view is not None else ()):
        find_executable(executable)
    folder = _run_folder(options, options.scenario.name)
    params_path = _write_params(options, options.scenario, folder)
    processes = loop_processes(options, options.scenario, os.path.abspath(params_path))
    if view is not None:
        processes += view_processes(view.host, view.port, os.path.abspath(params_path))
    print(f'run folder:     {folder}', file=sys.stderr, flush=True)
    monitor, children, failure, interrupted = _supervise(options, processes, folder)
    states_path = os.path.join(folder, STATES_FILE)
    if monitor.rows or (failure is None and interrupted is None):
        try:
            write_csv(states_path, monitor.rows)
        except OSError as error:
            raise CommandError(f'--out {folder}: cannot write {STATES_FILE}: '
                               f'{error.strerror or error}') from None
    else:
        states_path = None
    recorder = next((child for child in children if child.name == 'recorder'), None)
    return RunResult(folder, monitor, states_path, failure, interrupted, recorder)


def _supervise(options: RunOptions, processes, folder: str) -> tuple:
    """Start, follow and stop the processes; return (monitor, children, failure, signal)."""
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
            monitor = Monitor(context, options.rate)
            children = start_children(processes, folder, options.verbose)
            waited = wait_until_ready(monitor, processes, children, signals)
            if options.view is not None:
                print(f'view:           {options.view.url} (Foxglove: Open connection, '
                      'Foxglove WebSocket)', file=sys.stderr, flush=True)
            resume_plant(monitor, children, signals)
            print(f'started:        {", ".join(child.name for child in children)} ready '
                  f'after {waited:.2f} s; loop running ({options.mode}, {options.rate:g} Hz)',
                  file=sys.stderr, flush=True)
            progress = Progress(options.duration)
            follow(monitor, children, signals, progress, options.duration, options.rate)
            completed = True
            progress.update(monitor, force=True)
        except Interrupted:
            pass
        except RunError as error:
            failure = str(error)
        finally:
            if progress is not None:
                progress.end()
            stop_children(children, signals, verbose=options.verbose)
            if monitor is not None:
                monitor.destroy()
            rclpy.try_shutdown(context=context)
        # A signal during the stop after a complete run does not spoil the result.
        interrupted = None if completed else signals.first
    return monitor, children, failure, interrupted
