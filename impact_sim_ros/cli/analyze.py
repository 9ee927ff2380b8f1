"""
``impact-sim analyze``: the Lyapunov analysis of a recorded MCAP log (no ROS needed).

Reads ``LOG.mcap`` (``impact_sim_ros.bag.reader``), analyses it
(``impact_sim_ros.analysis``), prints a summary, and optionally writes the full result
as JSON and a figure. Exit code 0 when V decreases, 1 when the check finds a violation or the
loop is degraded (its held force undoes more than ``DEGRADED_SHARE`` of the damping, or V
grew), 2 when the log (or an option) is unusable. A truncated log (killed recorder) is analysed
up to its last complete record, with a warning on stderr.
"""

import json
import os
import sys
from typing import List, NamedTuple, Optional

from impact_sim_ros.cli import load_scenario_file, prepare_outputs, read_log_file, write_file
from impact_sim_ros.errors import CommandError, one_line

NAME = 'analyze'
VIOLATED = 1
DEGRADED = 1

DESCRIPTION = """\
Analyse a log recorded from the ROS loop (an MCAP file with /plant/state and
/controller/command): the Lyapunov function V at every state, a per-sample check that V rises
by no more than the held force's control-work mismatch explains (exit code 1 if it does), the
loop's command delay and hold share (exit code 1 if the loop is degraded: the held force's
mismatch work is more than a quarter of the dissipation, or V grew), the energy balance, every
contact with its restitution against (A15), and convergence. Parameters come from the log's
impact_sim_ros.parameters metadata unless --params-file is given."""


def add_parser(subparsers):
    """Add the ``analyze`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='analyse a recorded MCAP log (exit 0 decrease, 1 degraded or violated, '
                   '2 unusable)',
        description=DESCRIPTION)
    parser.add_argument('log', metavar='LOG.mcap', help='the recorded log')
    parser.add_argument(
        '--params-file', metavar='FILE',
        help='ROS 2 parameter file (YAML, as config/caseN.yaml) to use instead of the '
             "log's start parameters; parameter changes in the log still apply")
    parser.add_argument(
        '--json', metavar='FILE.json',
        help='write the full analysis as JSON; parent directories are created')
    parser.add_argument(
        '--plot', metavar='FILE.png',
        help='write the figure (x1, x2; fw; V on a log axis; dV/dt; the hold work against '
             'the dissipation; contacts shaded) as PNG')
    return parser


def _scenario(path):
    return None if path is None else load_scenario_file(path)


def _read(path):
    from impact_sim_ros.bag.reader import read_log
    return read_log_file(path, lambda: read_log(path))


def _plot(analysis, path) -> None:
    from impact_sim_ros.analysis import dvdt_curves, hold_curves, hold_note, impact_intervals
    from impact_sim_ros.plotting.figures import Panel, plot_arrays
    plant = analysis.params['plant']
    gains = analysis.params['controller']
    caption = '  '.join(f'{k}={v:g}' for k, v in {**plant, **gains}.items())
    title = (f'{os.path.basename(analysis.log["path"])}: verdict {analysis.verdict}'
             f'{" (truncated log)" if analysis.log["truncated"] else ""}\n{caption}')
    panels = (Panel('dV/dt [W]', dvdt_curves(analysis)),
              Panel('energy of V [J]', hold_curves(analysis), note=hold_note(analysis)))
    plot_arrays(path, analysis.t, analysis.x1, analysis.x2, analysis.fw, analysis.V,
                impact_intervals(analysis), title=title, extra_panels=panels)


class AnalyzeOptions(NamedTuple):
    """What ``analyze_log`` does besides the summary: its parameters and files to write."""

    params_file: Optional[str] = None
    json: Optional[str] = None
    plot: Optional[str] = None


def run(args) -> int:
    """Carry out ``impact-sim analyze`` (see ``add_parser``) and return the exit code."""
    options = AnalyzeOptions(params_file=args.params_file, json=args.json, plot=args.plot)
    return analyze_log(args.log, options, args.handler_prog)


def analyze_log(path: str, options: AnalyzeOptions, prog: str) -> int:
    """
    Analyse the log at ``path``: warnings on stderr, the summary and the files on stdout.

    Returns
    -------
    int
        0 when V decreases, ``DEGRADED`` or ``VIOLATED`` otherwise.

    Raises
    ------
    CommandError
        For an option or a log that cannot be used (one line).

    """
    prepare_outputs([('--json', options.json, None), ('--plot', options.plot, '.png')])
    scenario = _scenario(options.params_file)
    log = _read(path)
    from impact_sim_ros.analysis import analyze
    try:
        analysis = analyze(log, scenario)
    except ValueError as error:
        raise CommandError(error) from None
    except Exception as error:  # never a traceback for a strange log
        raise CommandError(f'{path}: cannot analyse the log: {type(error).__name__}: '
                           f'{error}') from None
    for warning in analysis.warnings:
        print(f'{prog}: warning: {one_line(warning)}', file=sys.stderr)
    written = _write(analysis, options)
    print(analysis.summary())
    for written_path in written:
        print(f'wrote:          {written_path}')
    if analysis.ok:
        return 0
    return DEGRADED if analysis.verdict == 'degraded' else VIOLATED


def _write(analysis, options: AnalyzeOptions) -> List[str]:
    def json_file(path: str) -> None:
        with open(path, 'w', encoding='utf-8') as stream:
            json.dump(analysis.to_json(), stream, indent=2, allow_nan=False)
            stream.write('\n')

    written = []
    if options.json is not None:
        written.append(write_file('--json', options.json, json_file))
    if options.plot is not None:
        written.append(write_file('--plot', options.plot, lambda path: _plot(analysis, path)))
    return written
