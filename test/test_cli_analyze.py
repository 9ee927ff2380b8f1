"""``impact-sim analyze``: exit codes 0 / 1 / 2, outputs and one-line errors."""

import json
import os
import struct
import subprocess
import sys

from impact_sim_ros.cli.main import main
from impact_sim_ros.model.scenario import preset
from mcap_fixtures import case_run, delayed_run, log_bytes, write_log, write_other_package_log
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
    # Five stacked panels of 300 px: x, fw, V, dV/dt and the hold work.
    assert png_size(figure) == (1200, 1500)
    assert data['loop']['source'] == 'lockstep commands'
    assert 'hold:           hold share 0.00' in out


def test_violation_exits_1(planted_log, capsys):
    code = main(['analyze', planted_log])
    out, _ = capsys.readouterr()
    assert code == 1
    assert 'VIOLATED' in out and 'violation:    t = 0.2 s' in out


@pytest.mark.parametrize('delay, code, verdict', [(1, 0, 'decrease'), (100, 1, 'degraded')])
def test_realtime_loop_exit_codes(folder, capsys, delay, code, verdict):
    # Case 3 at 1 kHz with the command of state k - d held in tick k, as /plant/applied says.
    path = folder / f'realtime_d{delay}.mcap'
    write_log(path, delayed_run(preset(3), 10.0, 1000.0, delay, max_command_delay=1.0),
              mode='realtime')
    report = folder / f'realtime_d{delay}.json'
    figure = folder / f'realtime_d{delay}.png'
    assert main(['analyze', str(path), '--json', str(report), '--plot', str(figure)]) == code
    out, err = capsys.readouterr()
    assert err == ''
    data = json.loads(report.read_text())
    loop = data['loop']
    assert data['verdict'] == verdict
    assert loop['source'] == '/plant/applied'
    assert loop['command_delay_p99_ticks'] == pytest.approx(delay, rel=1e-12)
    assert loop['fresh_share'] == 1.0
    assert png_size(figure) == (1200, 1500)
    if verdict == 'decrease':
        assert 'verdict:        V decreases' in out
        assert loop['hold_share'] < 0.07 and loop['degraded_by'] == []
    else:
        assert 'verdict:        DEGRADED' in out
        assert loop['hold_share'] > 0.25 and loop['degraded_by'] == ['hold_share']
        assert f'hold share {loop["hold_share"]:.3g} > 0.25' in out
        assert 'command delay p50 100, p99 100, max 100 tick(s)' in out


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
