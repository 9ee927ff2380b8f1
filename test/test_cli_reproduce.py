"""``impact-sim reproduce``: the figures and the report, the exit codes and the error paths."""

import os

from impact_sim_ros.analysis import claims
from impact_sim_ros.cli.main import main
from impact_sim_ros.plotting import figures
import pytest

ERROR_PREFIX = 'impact-sim reproduce: error: '
FIGURES = ['fig2-case1.png', 'fig3-case2.png', 'fig4-case3.png', 'fig5-case4.png',
           'fig6-case5.png']


def fake_draw(run, path):
    with open(path, 'wb') as stream:
        stream.write(b'figure')


def test_reproduce_writes_every_figure_and_the_report(tmp_path, capsys):
    out = tmp_path / 'paper'
    code = main(['reproduce', '--out', str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    assert sorted(os.listdir(out)) == sorted(FIGURES + ['REPORT.md'])
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    report = (out / 'REPORT.md').read_text()
    assert '](fig6-case5.png)' in report and '**FAIL**' not in report
    total = report.count('| pass |')
    assert f'claims:         {total} of {total} pass' in captured.out
    assert f'wrote:          {out / "REPORT.md"}' in captured.out


def test_a_failing_claim_exits_1_and_is_named(tmp_path, capsys, monkeypatch):
    conserved = claims.v_conserved
    monkeypatch.setattr(claims, 'v_conserved',
                        lambda case, result: conserved(case, result, tolerance=1e-15))
    monkeypatch.setattr(figures, 'plot_case_figure', fake_draw)
    code = main(['reproduce', '--out', str(tmp_path / 'strict')])
    captured = capsys.readouterr()
    assert code == 1
    assert 'FAIL case 1: marginally stable: V is constant' in captured.out
    assert '**FAIL**' in (tmp_path / 'strict' / 'REPORT.md').read_text()


@pytest.mark.parametrize('setup, args, message', [
    ('REPORT.md', ['--out', '{tmp}'], '--out {tmp}/REPORT.md: exists already'),
    ('fig3-case2.png', ['--out', '{tmp}'], '--out {tmp}/fig3-case2.png: exists already'),
    (None, ['--out', '{tmp}', '--report', '{tmp}/r.txt'],
     '--report {tmp}/r.txt: the file name must end in .md'),
    ('file', ['--out', '{tmp}/file'], '--out {tmp}/file: is not a directory'),
])
def test_bad_outputs_exit_2_with_one_line(tmp_path, capsys, monkeypatch, setup, args, message):
    monkeypatch.setattr(figures, 'plot_case_figure', fake_draw)
    if setup:
        (tmp_path / setup).write_text('keep me')
    code = main(['reproduce', *[arg.format(tmp=tmp_path) for arg in args]])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith(ERROR_PREFIX + message.format(tmp=tmp_path))
    assert captured.err.count('\n') == 1
    if setup:
        assert (tmp_path / setup).read_text() == 'keep me'


def test_unknown_option_is_a_usage_error(capsys):
    assert main(['reproduce', '--duration', '5']) == 2
    assert 'unrecognized arguments: --duration 5' in capsys.readouterr().err


def test_help_lists_the_verb(capsys):
    assert main(['--help']) == 0
    assert 'reproduce' in capsys.readouterr().out
    assert main(['reproduce', '--help']) == 0
    assert '--report FILE.md' in capsys.readouterr().out
