"""
``impact-sim simulate``: one offline simulation, a summary on stdout, optional CSV and PNG.

The scenario is a Table 1 preset (``--case``) or a ROS 2 parameter file (``--params-file``,
the format of ``impact_sim_ros.model.scenario``).
"""

import time

from impact_sim_ros.cli import (
    add_scenario_arguments, delay_ticks, positive_float, prepare_outputs, scenario_from_args,
    write_file)
from impact_sim_ros.errors import CommandError
from impact_sim_ros.model.params import stability_conditions
from impact_sim_ros.model.simulation import simulate

NAME = 'simulate'
CONTROL_MODES = ('continuous', 'sampled')
DEFAULT_DURATION = 20.0
DEFAULT_RATE = 1000.0
DEFAULT_SAMPLE_RATE = 1000.0

DESCRIPTION = """\
Simulate the manipulator-wall system and print a summary: contact intervals, the Lyapunov
function V (twice the mechanical energy, J) at the start and the end, and the paper's
stability conditions. Optionally write the trajectory as CSV (columns t [s], x1 [m], v1 [m/s],
x2 [m], v2 [m/s], fw [N], f [N], V [J]) and the paper-style figure as PNG."""


def add_parser(subparsers):
    """Add the ``simulate`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='run one simulation (Table 1 case or parameter file)',
        description=DESCRIPTION)
    add_scenario_arguments(parser)
    parser.add_argument(
        '--duration', type=positive_float('s'), default=DEFAULT_DURATION, metavar='S',
        help=f'simulated time [s] (default {DEFAULT_DURATION:g})')
    parser.add_argument(
        '--control', choices=CONTROL_MODES, default='continuous',
        help='control law (3) evaluated continuously, or sampled and held (zero-order hold) '
             'at --sample-rate (default continuous)')
    parser.add_argument(
        '--rate', type=positive_float('Hz'), default=DEFAULT_RATE, metavar='HZ',
        help=f'output rate of the result and the CSV [Hz]: rows at t = k / rate, and at '
             f't = duration if that falls between (default {DEFAULT_RATE:g})')
    parser.add_argument(
        '--sample-rate', type=positive_float('Hz'), default=DEFAULT_SAMPLE_RATE, metavar='HZ',
        help=f'controller sampling rate with --control sampled [Hz]; ignored otherwise '
             f'(default {DEFAULT_SAMPLE_RATE:g})')
    parser.add_argument(
        '--delay', type=delay_ticks(), default=0, metavar='D',
        help='the loop delay d with --control sampled [ticks]: the force held over tick k is '
             'the law at the state of tick k - d, f = 0 while k < d; what '
             "'impact-sim run --mode lockstep --delay D' records (default 0)")
    parser.add_argument(
        '--out', metavar='FILE.csv',
        help='write the trajectory as CSV (header t,x1,v1,x2,v2,fw,f,V); parent directories '
             'are created')
    parser.add_argument(
        '--plot', metavar='FILE.png',
        help='write the figure (x1, x2 [m]; fw [N]; V [J] on a log axis; contact shaded) as '
             'PNG, 1200 x 900 px; parent directories are created')
    return parser


def _contact_lines(result):
    intervals = result.contact_intervals
    t0 = float(result.t[0])
    if not intervals:
        return ['contact:        none']
    # An interval already open at t0 began before the simulation: it is no impact.
    impacts = sum(1 for interval in intervals if interval.start > t0)
    lines = [f'contact:        {len(intervals)} interval(s), {impacts} impact(s); '
             f'first at t = {intervals[0].start:.6g} s']
    last = intervals[-1]
    if last.ongoing:
        lines.append(f'last contact:   ongoing at the end (since t = {last.start:.6g} s, '
                     f'{result.t[-1] - last.start:.6g} s): permanent within the run')
    else:
        lines.append(f'last contact:   ended at t = {last.end:.6g} s (not permanent)')
    return lines


def summary(result, duration: float, rate: float) -> str:
    """Return the human-readable summary of ``result`` printed by ``simulate``."""
    scenario = result.scenario
    control = result.control
    if control == 'sampled':
        control += f' at {result.sample_rate:g} Hz'
        if result.delay:
            control += f', delay {result.delay} ticks'
    v_start, v_end = float(result.V[0]), float(result.V[-1])
    ratio = f'{v_end / v_start:.6g}' if v_start > 0.0 else 'n/a (V(0) = 0)'
    lines = [
        f'scenario:       {scenario.name}',
        f'control:        {control}',
        f'duration:       {duration:g} s, output at {rate:g} Hz ({result.t.size} samples)',
        *_contact_lines(result),
        f'V(0):           {v_start:.6g} J',
        f'V(end):         {v_end:.6g} J',
        f'V(end)/V(0):    {ratio}',
        'stability:',
    ]
    for condition in stability_conditions(scenario.plant, scenario.gains):
        verdict = 'holds' if condition.holds else 'VIOLATED'
        lines.append(f'  {condition.equation:5} {condition.expression:13} '
                     f'value {condition.value:g}: {verdict}')
    return '\n'.join(lines)


def run(args) -> int:
    """Carry out ``impact-sim simulate`` (see ``add_parser``) and return the exit code."""
    # Output paths first: a typo there should not cost a whole simulation.
    if args.delay and args.control != 'sampled':
        raise CommandError(f'--delay {args.delay}: only with --control sampled (a continuous '
                           'law is held over no tick)')
    prepare_outputs([('--out', args.out, None), ('--plot', args.plot, '.png')])
    scenario = scenario_from_args(args)
    started = time.perf_counter()
    try:
        result = simulate(scenario, duration=args.duration, control=args.control,
                          sample_rate=args.sample_rate, output_rate=args.rate, delay=args.delay)
    except ValueError as error:
        raise CommandError(error) from None
    elapsed = time.perf_counter() - started
    # Files before the summary: a closed stdout (`| head`) must not lose them.
    written = []
    if args.out is not None:
        written.append(write_file('--out', args.out, result.to_csv))
    if args.plot is not None:
        # matplotlib is imported only when a figure is wanted: it dominates the start-up time.
        from impact_sim_ros.plotting.figures import plot_result
        written.append(write_file('--plot', args.plot, lambda path: plot_result(result, path)))
    print(summary(result, args.duration, args.rate))
    print(f'computed in:    {elapsed:.3g} s')
    for path in written:
        print(f'wrote:          {path}')
    return 0
