"""
The paper reproduced: Table 1's cases simulated for 20 s, their claims judged, the report.

``run_cases`` simulates the five presets as the paper did (continuous control, 20 s) and finds
their impacts; ``judge`` evaluates every claim of ``claims`` on them; ``render_report`` writes
the Markdown report; ``reproduce`` does all of it into a folder, one PNG per figure (drawn by a
function the caller passes, as plotting sits above this layer) and ``REPORT.md``.
The simulation is deterministic, so the same machine writes the same report byte for byte.
"""

from dataclasses import dataclass
import os
from typing import Callable, List, NamedTuple, Optional, Sequence, Tuple

from impact_sim_ros.analysis import claims
from impact_sim_ros.analysis.impacts import Impact, simulation_impacts
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.scenario import CASES, preset
from impact_sim_ros.model.simulation import simulate, SimulationResult

DURATION = 20.0
# Fine enough for the figures and for the impacts' interpolation (contacts last 86-300 ms).
OUTPUT_RATE = 1000.0
REPORT_FILE = 'REPORT.md'
# Table 1: the paper's figure of each case and what it shows.
FIGURES = {1: 2, 2: 3, 3: 4, 4: 5, 5: 6}
SHOWS = {
    1: 'marginally stable, elastic: periodic, neither grows nor decays',
    2: 'marginally stable, lossy collision: the collision alone stabilises',
    3: 'stably controlled',
    4: 'as 3, larger p: decays faster',
    5: 'as 3, pushing: continuous contact is reached much sooner, contact force oscillates '
       'then settles',
}
# Cases in which no damper acts during contact: (A16) should hold closely there.
UNDAMPED = (1, 2)


@dataclass(frozen=True)
class CaseRun:
    """One case simulated: its figure number, the result and its impacts."""

    case: int
    figure: int
    result: SimulationResult
    impacts: Tuple[Impact, ...]

    @property
    def figure_file(self) -> str:
        return figure_file(self.case)


class ReproduceOptions(NamedTuple):
    """Where ``reproduce`` writes: the folder of the figures and the report's path."""

    out: str
    report: Optional[str] = None  # default: out/REPORT.md

    @property
    def report_path(self) -> str:
        return self.report if self.report is not None else os.path.join(self.out, REPORT_FILE)


@dataclass(frozen=True)
class Reproduction:
    """What ``reproduce`` did: the runs, every claim judged and the files written."""

    runs: Tuple[CaseRun, ...]
    claims: Tuple[claims.Claim, ...]
    files: Tuple[str, ...]

    @property
    def passed(self) -> bool:
        """Whether every claim passed."""
        return all(claim.passed for claim in self.claims)


def figure_file(case: int) -> str:
    """Return the PNG's name of case ``case``, e.g. ``fig2-case1.png``."""
    return f'fig{FIGURES[case]}-case{case}.png'


def run_cases(cases: Sequence[int] = CASES) -> Tuple[CaseRun, ...]:
    """Simulate each case for 20 s with continuous control and find its impacts."""
    runs = []
    for case in cases:
        result = simulate(preset(case), duration=DURATION, output_rate=OUTPUT_RATE)
        runs.append(CaseRun(case=case, figure=FIGURES[case], result=result,
                            impacts=tuple(simulation_impacts(result))))
    return tuple(runs)


def _first_approach(run: CaseRun) -> float:
    return next(impact.v_approach for impact in run.impacts if impact.v_approach is not None)


def case_claims(run: CaseRun) -> List[claims.Claim]:
    """Return the claims about one case alone, in the order the report lists them."""
    case, result = run.case, run.result
    judged = {
        1: lambda: [claims.v_conserved(case, result), claims.periodic(case, result)],
        2: lambda: [claims.v_never_increases(case, result),
                    claims.lossless_between_contacts(case, result),
                    claims.ratio_rounds_to(case, result)],
        3: lambda: [claims.v_never_increases(case, result), claims.ratio_below(case, result),
                    claims.still_bouncing(case, result)],
        4: lambda: [claims.v_never_increases(case, result), claims.ratio_below(case, result),
                    claims.still_bouncing(case, result)],
        5: lambda: [claims.v_never_increases(case, result),
                    claims.permanent_contact_within(case, result),
                    claims.at_equilibrium(case, result), claims.force_settles(case, result)],
    }[case]()
    judged.append(claims.free_collision(case, result.scenario, _first_approach(run)))
    if case in UNDAMPED:
        judged.append(claims.restitution_close(case, run.impacts))
    else:
        judged.append(claims.restitution_below(case, run.impacts))
    return judged


def judge(runs: Sequence[CaseRun]) -> Tuple[claims.Claim, ...]:
    """Return every claim: each case's, then the comparison of cases 3 and 4."""
    by_case = {run.case: run for run in runs}
    judged = [claim for run in runs for claim in case_claims(run)]
    if 3 in by_case and 4 in by_case:
        judged.append(claims.faster_with_larger_p(3, by_case[3].result, 4, by_case[4].result))
    return tuple(judged)


def check_outputs(options: ReproduceOptions) -> None:
    """
    Refuse to overwrite: the report or a figure that exists already.

    Raises
    ------
    ParameterError
        Naming the option and the file found.

    """
    if not options.out:
        raise ParameterError('--out: empty folder name')
    if os.path.lexists(options.out) and not os.path.isdir(options.out):
        raise ParameterError(f'--out {options.out}: is not a directory')
    if options.report is not None and not options.report.lower().endswith('.md'):
        raise ParameterError(f'--report {options.report}: the file name must end in .md')
    targets = [('--out' if options.report is None else '--report', options.report_path)]
    targets += [('--out', os.path.join(options.out, figure_file(case))) for case in CASES]
    for option, path in targets:
        if os.path.lexists(path):
            raise ParameterError(f'{option} {path}: exists already; choose a new folder '
                                 '(nothing is overwritten)')


def reproduce(options: ReproduceOptions,
              draw: Callable[[CaseRun, str], None]) -> Reproduction:
    """
    Simulate the cases, judge the claims, draw the figures and write the report.

    Parameters
    ----------
    options : ReproduceOptions
        The folder of the figures and the report's path.
    draw : callable
        ``draw(run, path)`` writes the PNG of one case to ``path``.

    Returns
    -------
    Reproduction

    Raises
    ------
    ParameterError
        If an output exists already (``check_outputs``), before anything is simulated.

    """
    check_outputs(options)
    runs = run_cases()
    judged = judge(runs)
    os.makedirs(options.out, exist_ok=True)
    files = []
    for run in runs:
        path = os.path.join(options.out, run.figure_file)
        draw(run, path)
        files.append(path)
    report = options.report_path
    folder = os.path.relpath(options.out, os.path.dirname(os.path.abspath(report)))
    os.makedirs(os.path.dirname(os.path.abspath(report)), exist_ok=True)
    with open(report, 'w', encoding='utf-8') as stream:
        stream.write(render_report(runs, judged, folder))
    files.append(report)
    return Reproduction(runs=runs, claims=judged, files=tuple(files))


def _verdict(claim: claims.Claim) -> str:
    return 'pass' if claim.passed else '**FAIL**'


def _cell(text: str) -> str:
    return text.replace('|', '\\|')


def _claim_table(judged: Sequence[claims.Claim]) -> List[str]:
    lines = ['| claim | measured | tolerance | verdict |', '|---|---|---|---|']
    lines += [f'| {_cell(c.statement)} | {_cell(c.measured)} | {_cell(c.tolerance)} | '
              f'{_verdict(c)} |' for c in judged]
    lines.append('')
    lines += [f'- Tolerance of "{c.statement}": {c.why}.' for c in judged]
    return lines


def _impact_table(run: CaseRun) -> List[str]:
    lines = ['| impact | t [s] | v0 [m/s] | e measured | e (A16) | difference |',
             '|---|---|---|---|---|---|']
    for number, impact in enumerate(run.impacts, start=1):
        if impact.e_measured is None or impact.e_predicted is None:
            # A contact still open at 20 s has no rebound; one open at t = 0, no approach.
            approach = '' if impact.v_approach is None else f'{impact.v_approach:.4g}'
            predicted = '' if impact.e_predicted is None else f'{impact.e_predicted:.4f}'
            ending = 'ongoing at 20 s' if impact.ongoing else 'no approach'
            lines.append(f'| {number} | {impact.t_start:.4f} | {approach} | ({ending}) | '
                         f'{predicted} | |')
            continue
        lines.append(f'| {number} | {impact.t_start:.4f} | {impact.v_approach:.4g} | '
                     f'{impact.e_measured:.4f} | {impact.e_predicted:.4f} | '
                     f'{impact.e_measured - impact.e_predicted:+.4f} |')
    return lines


def _case_section(run: CaseRun, judged: Sequence[claims.Claim], folder: str) -> List[str]:
    scenario = run.result.scenario
    values = {**scenario.plant.to_dict(), **scenario.gains.to_dict()}
    parameters = ', '.join(f'{name} = {value:g}' for name, value in values.items())
    image = run.figure_file if folder in ('', '.') else f'{folder}/{run.figure_file}'
    return [
        f'## Case {run.case} (Fig. {run.figure}): {SHOWS[run.case]}', '',
        f'{parameters}; x1(0) = -0.1 m, at rest.', '',
        f'![Fig. {run.figure}: case {run.case}, x1 and x2, fw over 20 s]({image})', '',
        *_claim_table(judged), '',
        f'Each impact of case {run.case} against (A16):', '',
        *_impact_table(run), '']


HEADER = """\
# The paper reproduced: Figs. 2-6 and their claims

Shoji, Inaba, Fukuda (1992), Table 1, cases 1-5: each simulated for 20 s with the continuous
control law (3), from rest at x1 = -0.1 m (MODEL.md), and each claim the paper and MODEL.md
make about it judged against a stated tolerance. Regenerate with `impact-sim reproduce`.
"""


def _a15_note(runs: Sequence[CaseRun]) -> List[str]:
    """Return the paragraph on (A15) in the loop, with the figures of the damped cases."""
    damped = [run for run in runs if run.case not in UNDAMPED]
    impacts = [impact for run in damped for impact in run.impacts
               if impact.e_measured is not None and impact.e_predicted is not None]
    if not impacts:
        return []
    gaps = [impact.e_predicted - impact.e_measured for impact in impacts]
    durations = [impact.duration for impact in impacts]
    cases = ', '.join(str(run.case) for run in damped)
    return [
        '## A note on (A15) in the closed loop', '',
        '(A16) is the restitution of two free masses, and the free-collision claim of each case '
        'holds it to 1e-8. In the loop, MODEL.md expects a measured e to differ from it "by a '
        'small amount". That holds where no damper acts during contact (cases '
        f'{", ".join(map(str, UNDAMPED))}: within {claims.RESTITUTION_TOLERANCE:g}). In cases '
        f'{cases} the dampers act through contacts of {min(durations):.2g}-'
        f'{max(durations):.2g} s and take another {min(gaps):.2g}-{max(gaps):.2g} off e, '
        "which is not small: there the report holds only the order (e below (A16)'s), and "
        "MODEL.md's sentence should say so.", '']


def render_report(runs: Sequence[CaseRun], judged: Sequence[claims.Claim],
                  folder: str = '') -> str:
    """Return the Markdown report; figures are linked as ``folder/figN-caseM.png``."""
    passed = sum(claim.passed for claim in judged)
    verdict = 'all pass' if passed == len(judged) else f'{len(judged) - passed} FAIL'
    lines = [HEADER, f'**{passed} of {len(judged)} claims pass ({verdict}).**', '']
    for run in runs:
        own = [claim for claim in judged if claim.case == str(run.case)]
        lines += _case_section(run, own, folder)
    single = {str(run.case) for run in runs}
    shared = [claim for claim in judged if claim.case not in single]
    if shared:
        lines += ['## Cases 3 and 4 compared', '', *_claim_table(shared), '']
    lines += _a15_note(runs)
    return '\n'.join(lines)
