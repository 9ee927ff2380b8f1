"""
The run of ``impact-sim run``: the ROS 2 closed loop, recorded, as three processes.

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
   graph (see ``missing_endpoints``, ``impact_sim_ros.orchestration.closed_loop``), this node's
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

import os
import shutil
from typing import List, Optional, Tuple

from impact_sim_ros.errors import CommandError
from impact_sim_ros.orchestration.closed_loop import RECORDING_FILE
from impact_sim_ros.orchestration.inputs import default_run_folder, prepare_output
from impact_sim_ros.orchestration.progress import ProgressLine
from impact_sim_ros.ros.monitor import Monitor

PARAMS_FILE = 'params.yaml'
STATES_FILE = 'states.csv'
ANALYSIS_JSON = 'analysis.json'
ANALYSIS_PLOT = 'analysis.png'
EXECUTABLES = ('recorder', 'plant', 'controller')
CSV_HEADER = ('t', 'x1', 'v1', 'x2', 'v2', 'fw')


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
