"""analysis.reproduction: every claim of the paper holds, and doc/REPRODUCTION.md is current."""

import dataclasses
import math
import os
import re

from impact_sim_ros.analysis import reproduction
from impact_sim_ros.errors import ParameterError
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, 'doc', 'REPRODUCTION.md')
DOC_FIGURES = os.path.join(ROOT, 'doc', 'reproduction')
MAX_FIGURE_BYTES = 200_000
NUMBER = re.compile(r'[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?')
# Below this, a printed figure is rounding noise (V's drift, its largest rise): any two match.
NOISE = 1e-9


@pytest.fixture(scope='module')
def runs():
    return reproduction.run_cases()


@pytest.fixture(scope='module')
def judged(runs):
    return reproduction.judge(runs)


def test_every_claim_holds(judged):
    failed = [f'case {c.case}: {c.statement}: {c.measured} ({c.tolerance})'
              for c in judged if not c.passed]
    assert not failed, '\n'.join(failed)
    assert {claim.case for claim in judged} == {'1', '2', '3', '4', '5', '3, 4'}
    # Each case: its own claims, the free collision and (A15) at its impacts.
    for case in reproduction.FIGURES:
        assert sum(claim.case == str(case) for claim in judged) >= 4


def test_a_broken_case_fails_its_claims_and_the_report_says_so(runs):
    case3 = runs[2]
    growing = dataclasses.replace(case3.result, V=case3.result.V * (1.0 + case3.result.t))
    broken = (*runs[:2], dataclasses.replace(case3, result=growing), *runs[3:])
    judged = reproduction.judge(broken)
    failed = {claim.statement for claim in judged if not claim.passed}
    assert any(statement.startswith('V never increases') for statement in failed)
    assert any(statement.startswith('stably controlled') for statement in failed)
    report = reproduction.render_report(broken, judged)
    assert f'({len(failed)} FAIL)' in report and '**FAIL**' in report


def _last_digit(text: str) -> float:
    """Return the unit of the last printed digit of a number as written, e.g. 1e-4."""
    mantissa, _, exponent = text.partition('e')
    decimals = len(mantissa.partition('.')[2])
    return 10.0 ** (int(exponent or 0) - decimals)


def test_the_committed_doc_is_what_the_code_generates(runs, judged):
    generated = reproduction.render_report(runs, judged, 'reproduction')
    with open(DOC, encoding='utf-8') as stream:
        committed = stream.read()
    assert NUMBER.sub('#', generated) == NUMBER.sub('#', committed), (
        'doc/REPRODUCTION.md is stale: regenerate it (README, "impact-sim reproduce")')
    for new, old in zip(NUMBER.findall(generated), NUMBER.findall(committed)):
        allowed = 1.01 * _last_digit(old) + NOISE + 1e-4 * abs(float(old))
        assert math.isclose(float(new), float(old), rel_tol=0.0, abs_tol=allowed), (new, old)


def test_the_committed_figures_are_the_linked_ones_and_small(runs):
    with open(DOC, encoding='utf-8') as stream:
        linked = re.findall(r'\]\(reproduction/([^)]+)\)', stream.read())
    assert linked == [run.figure_file for run in runs]
    for name in linked:
        size = os.path.getsize(os.path.join(DOC_FIGURES, name))
        assert 0 < size < MAX_FIGURE_BYTES, f'{name}: {size} bytes'


def fake_draw(run, path):
    with open(path, 'wb') as stream:
        stream.write(f'case {run.case}'.encode())


def test_reproduce_writes_the_figures_and_the_report(tmp_path):
    options = reproduction.ReproduceOptions(out=str(tmp_path / 'figures'),
                                            report=str(tmp_path / 'REPRODUCTION.md'))
    result = reproduction.reproduce(options, fake_draw)
    assert result.passed
    names = [os.path.basename(path) for path in result.files]
    assert names == [f'fig{n}-case{c}.png' for c, n in reproduction.FIGURES.items()] + [
        'REPRODUCTION.md']
    report = (tmp_path / 'REPRODUCTION.md').read_text()
    assert '](figures/fig2-case1.png)' in report
    assert (tmp_path / 'figures' / 'fig6-case5.png').read_bytes() == b'case 5'


@pytest.mark.parametrize('existing, report, message', [
    ('REPORT.md', None, '--out {out}/REPORT.md: exists already'),
    ('fig4-case3.png', None, '--out {out}/fig4-case3.png: exists already'),
    (None, 'notes.txt', '--report notes.txt: the file name must end in .md'),
])
def test_outputs_are_never_overwritten(tmp_path, existing, report, message):
    out = str(tmp_path)
    if existing:
        (tmp_path / existing).write_text('keep me')
    options = reproduction.ReproduceOptions(out=out, report=report)
    with pytest.raises(ParameterError, match=re.escape(message.format(out=out))):
        reproduction.reproduce(options, fake_draw)
    if existing:
        assert (tmp_path / existing).read_text() == 'keep me'


def test_an_out_that_is_a_file_is_refused(tmp_path):
    path = tmp_path / 'file'
    path.write_text('')
    with pytest.raises(ParameterError, match='is not a directory'):
        reproduction.check_outputs(reproduction.ReproduceOptions(out=str(path)))
