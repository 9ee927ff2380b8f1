"""
``impact-sim reproduce``: the paper's Figs. 2-6 regenerated and its claims judged.

Simulates Table 1's cases 1-5 for 20 s (``impact_sim_ros.analysis.reproduction``), writes one
PNG per figure into ``--out`` and ``REPORT.md`` with every claim, its measured figure, its
tolerance and pass or fail. Exit code 0 when every claim passes, 1 when one fails, 2 for an
unusable option (an output that exists already is never overwritten).
"""

from impact_sim_ros.cli import default_run_folder
from impact_sim_ros.errors import CommandError, ParameterError

NAME = 'reproduce'
FAILED = 1
# The library's REPORT_FILE; not imported from it here: that would load NumPy and SciPy at the
# start of every verb.
REPORT_FILE = 'REPORT.md'

DESCRIPTION = f"""\
Reproduce the paper: simulate Table 1's cases 1-5 for 20 s with the continuous control law,
draw Figs. 2-6 as the paper does (x1 and x2, fw against time; one PNG per figure) and write
{REPORT_FILE}: each claim the paper and MODEL.md make about each case (V constant in case 1,
the collisions alone stabilising case 2, case 4 faster than case 3, case 5's permanent contact
at the equilibrium, (A15) at every impact, ...), the figure measured for it, the tolerance and
why, and pass or fail. Exit code 0 if every claim passes, 1 if one fails."""


def add_parser(subparsers):
    """Add the ``reproduce`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help="the paper's Figs. 2-6 and claims (exit 0 all pass, 1 a claim fails)",
        description=DESCRIPTION)
    parser.add_argument(
        '--out', metavar='DIR',
        help='folder of the figures (figN-caseM.png) and, by default, the report; created '
             'with its parents; no file in it is overwritten (default: a new folder '
             'runs/YYYYmmdd-HHMMSS-reproduce)')
    parser.add_argument(
        '--report', metavar='FILE.md',
        help=f'write the report here instead of DIR/{REPORT_FILE}; it links the figures '
             'relative to itself (doc/REPRODUCTION.md is made with --out doc/reproduction '
             '--report doc/REPRODUCTION.md)')
    return parser


def run(args) -> int:
    """Carry out ``impact-sim reproduce`` (see ``add_parser``) and return the exit code."""
    # The library and matplotlib are imported only here: they dominate the start-up time.
    from impact_sim_ros.analysis.reproduction import reproduce, ReproduceOptions
    from impact_sim_ros.plotting.figures import plot_case_figure
    out = args.out if args.out is not None else default_run_folder(NAME)
    options = ReproduceOptions(out=out, report=args.report)
    try:
        result = reproduce(options, plot_case_figure)
    except ParameterError as error:
        raise CommandError(error) from None
    except OSError as error:
        raise CommandError(f'--out {out}: {error.strerror or error}') from None
    passed = sum(claim.passed for claim in result.claims)
    print(f'claims:         {passed} of {len(result.claims)} pass')
    for claim in result.claims:
        if not claim.passed:
            print(f'FAIL case {claim.case}: {claim.statement}: {claim.measured} '
                  f'(tolerance {claim.tolerance})')
    for path in result.files:
        print(f'wrote:          {path}')
    return 0 if result.passed else FAILED
