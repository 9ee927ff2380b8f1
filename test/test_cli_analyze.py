"""``impact-sim analyze``: exit codes 0 / 1 / 2, outputs and one-line errors."""

import json
import os
import struct
import subprocess
import sys

from impact_sim_ros.cli.main import main
from mcap_fixtures import case_run, log_bytes, write_log, write_other_package_log
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ERROR_PREFIX = 'impact-sim analyze: error: '
WARNING_PREFIX = 'impact-sim analyze: warning: '


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp('cli_analyze')


@pytest.fixture(scope='module')
def good_log(folder):
    path = folder / 'case3.mcap'
    write_log(path, case_run(3, 20.0))
    return str(path)


@pytest.fixture(scope='module')
def planted_log(folder):
    run = case_run(3, 20.0).copy()
    run.v2[200] = 0.05
    path = folder / 'planted.mcap'
    write_log(path, run)
    return str(path)


def png_size(path):
    with open(path, 'rb') as stream:
        head = stream.read(24)
    assert head[:8] == b'\x89PNG\r\n\x1a\n'
    return struct.unpack('>II', head[16:24])


def test_decrease_exits_0_with_json_and_plot(good_log, folder, capsys):
    report = folder / 'out' / 'report.json'
    figure = folder / 'out' / 'figure.png'
    code = main(['analyze', good_log, '--json', str(report), '--plot', str(figure)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert err == ''
    assert 'verdict:        V decreases' in out
    assert f'wrote:          {report}' in out
    data = json.loads(report.read_text())
    assert data['verdict'] == 'decrease'
    assert data['samples'] == 20001
    assert len(data['impacts']) == len(case_run(3, 20.0).result.contact_intervals)
    # Four stacked panels of 300 px: x, fw, V and dV/dt.
    assert png_size(figure) == (1200, 1200)


def test_violation_exits_1(planted_log, capsys):
    code = main(['analyze', planted_log])
    out, _ = capsys.readouterr()
    assert code == 1
    assert 'VIOLATED' in out and 'violation:    t = 0.2 s' in out


def assert_unusable(argv, capsys, expected):
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ''
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(ERROR_PREFIX) and expected in lines[0], lines[0]
    assert 'Traceback' not in err


def test_unusable_inputs_exit_2_with_one_line(folder, capsys):
    noise = folder / 'noise.mcap'
    noise.write_bytes(np.random.default_rng(3).bytes(4096))
    assert_unusable(['analyze', str(noise)], capsys, 'not an MCAP file')
    empty = folder / 'empty.mcap'
    empty.write_bytes(b'')
    assert_unusable(['analyze', str(empty)], capsys, 'empty file')
    other = folder / 'other.mcap'
    write_other_package_log(other)
    assert_unusable(['analyze', str(other)], capsys, 'no /plant/state topic')
    no_state = folder / 'no_state.mcap'
    write_log(no_state, case_run(3, 20.0), topics=['/controller/command', '/clock'])
    assert_unusable(['analyze', str(no_state)], capsys, 'no /plant/state topic')
    assert_unusable(['analyze', str(folder / 'missing.mcap')], capsys, 'no such file')
    assert_unusable(['analyze', str(folder)], capsys, 'is a directory')
    early = folder / 'early.mcap'
    early.write_bytes(log_bytes(case_run(3, 20.0))[:3000])
    assert_unusable(['analyze', str(early)], capsys, 'truncated')


def test_option_errors_exit_2(good_log, folder, capsys):
    assert_unusable(['analyze', good_log, '--plot', str(folder / 'figure.jpg')], capsys,
                    'must end in .png')
    assert_unusable(['analyze', good_log, '--params-file', str(folder / 'none.yaml')], capsys,
                    'cannot read')
    no_parameters = folder / 'no_parameters.mcap'
    write_log(no_parameters, case_run(3, 20.0), parameters=False)
    assert_unusable(['analyze', str(no_parameters)], capsys, '--params-file')


def test_params_file_supplies_the_parameters(folder, capsys):
    path = folder / 'bare.mcap'
    write_log(path, case_run(3, 20.0), parameters=False)
    code = main(['analyze', str(path), '--params-file', os.path.join(ROOT, 'config',
                                                                     'case3.yaml')])
    out, _ = capsys.readouterr()
    assert code == 0
    assert 'parameters:     from scenario' in out


def test_truncated_log_is_analysed_with_a_warning(folder, capsys):
    path = folder / 'cut.mcap'
    data = log_bytes(case_run(3, 20.0))
    path.write_bytes(data[:int(len(data) * 0.7)])
    code = main(['analyze', str(path)])
    out, err = capsys.readouterr()
    assert code == 0
    assert any(line.startswith(WARNING_PREFIX) and 'truncated' in line
               for line in err.splitlines()), err
    assert 'TRUNCATED' in out


def test_help_lists_the_verb(capsys):
    assert main(['--help']) == 0
    assert 'analyze' in capsys.readouterr().out
    assert main(['analyze', '--help']) == 0
    assert '--params-file' in capsys.readouterr().out


def test_runs_as_a_process_without_traceback(folder, good_log):
    noise = folder / 'noise_process.mcap'
    noise.write_bytes(b'\x89MCAP0\r\n' + np.random.default_rng(5).bytes(3000))
    environment = dict(os.environ, PYTHONPATH=ROOT)
    for path, expected in ((good_log, 0), (str(noise), 2)):
        result = subprocess.run(
            [sys.executable, '-m', 'impact_sim_ros.cli.main', 'analyze', path],
            capture_output=True, text=True, env=environment, check=False, timeout=120)
        assert result.returncode == expected, result.stderr
        assert 'Traceback' not in result.stderr
