"""``impact-sim simulate``: outputs against simulate(), the summary and every error path."""

import csv
import os
import struct
import subprocess
import sys

from impact_sim_ros.cli.main import main
from impact_sim_ros.model.scenario import load_scenario, preset
from impact_sim_ros.model.simulation import simulate
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_DIR = os.path.join(ROOT, 'config')
HEADER = ['t', 'x1', 'v1', 'x2', 'v2', 'fw', 'f', 'V']
ERROR_PREFIX = 'impact-sim simulate: error: '


def read_csv(path):
    with open(path, newline='', encoding='utf-8') as stream:
        rows = list(csv.reader(stream))
    return rows[0], np.array(rows[1:], dtype=float)


def png_size(path):
    with open(path, 'rb') as stream:
        head = stream.read(24)
    assert head[:8] == b'\x89PNG\r\n\x1a\n', f'{path} is not a PNG file'
    return struct.unpack('>II', head[16:24])


def expected_columns(result):
    return np.column_stack([getattr(result, name) for name in HEADER])


def assert_matches(data, result):
    expected = expected_columns(result)
    assert data.shape == expected.shape
    # Per-column scale: a CSV may round each value to fewer digits than a double holds.
    scale = np.maximum(np.max(np.abs(expected), axis=0), 1e-300)
    np.testing.assert_allclose(data / scale, expected / scale, rtol=0.0, atol=1e-9)


def test_case_csv_and_png(tmp_path, capsys):
    out = tmp_path / 'out' / 'case3.csv'
    plot = tmp_path / 'fig' / 'case3.png'
    code = main(['simulate', '--case', '3', '--duration', '1.5', '--rate', '200',
                 '--out', str(out), '--plot', str(plot)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.err == ''
    header, data = read_csv(out)
    assert header == HEADER
    assert data.shape[0] == round(1.5 * 200) + 1
    assert_matches(data, simulate(preset(3), duration=1.5, output_rate=200.0))
    assert png_size(plot) == (1200, 900)
    stdout = captured.out
    for text in ('case3', 'continuous', 'V(0)', 'V(end)/V(0)', '(13)', '(15)', '(18)',
                 str(out), str(plot)):
        assert text in stdout


def test_sampled_control_uses_sample_rate(tmp_path, capsys):
    out = tmp_path / 'sampled.csv'
    code = main(['simulate', '--case', '4', '--duration', '1', '--control', 'sampled',
                 '--sample-rate', '250', '--rate', '100', '--out', str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    header, data = read_csv(out)
    assert header == HEADER
    assert data.shape[0] == 101
    expected = simulate(preset(4), duration=1.0, control='sampled', sample_rate=250.0,
                        output_rate=100.0)
    assert_matches(data, expected)
    assert 'sampled at 250 Hz' in captured.out


def test_sampled_control_with_a_delay_is_the_delayed_loop(tmp_path, capsys):
    out = tmp_path / 'delayed.csv'
    code = main(['simulate', '--case', '3', '--duration', '0.5', '--control', 'sampled',
                 '--sample-rate', '200', '--rate', '200', '--delay', '4', '--out', str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    expected = simulate(preset(3), duration=0.5, control='sampled', sample_rate=200.0,
                        output_rate=200.0, delay=4)
    assert_matches(read_csv(out)[1], expected)
    np.testing.assert_array_equal(expected.f[:4], 0.0)
    assert 'sampled at 200 Hz, delay 4 ticks' in captured.out


def test_params_file_equals_preset(tmp_path, capsys):
    out = tmp_path / 'case5.csv'
    path = os.path.join(CONFIG_DIR, 'case5.yaml')
    code = main(['simulate', '--params-file', path, '--duration', '1', '--out', str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert 'case5' in captured.out
    _, data = read_csv(out)
    assert data.shape[0] == 1001
    assert_matches(data, simulate(load_scenario(path), duration=1.0))


def test_summary_without_outputs(capsys):
    assert main(['simulate', '--case', '1', '--duration', '0.5']) == 0
    captured = capsys.readouterr()
    assert 'wrote' not in captured.out
    assert 'contact:' in captured.out


def test_console_module_in_subprocess(tmp_path):
    out = tmp_path / 'sub' / 'run.csv'
    plot = tmp_path / 'sub' / 'run.png'
    result = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'simulate', '--case', '5',
         '--duration', '0.5', '--out', str(out), '--plot', str(plot)],
        cwd=ROOT, capture_output=True, text=True, check=False, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ''
    header, data = read_csv(out)
    assert header == HEADER
    assert data.shape[0] == 501
    assert_matches(data, simulate(preset(5), duration=0.5))
    assert png_size(plot) == (1200, 900)

    failed = subprocess.run(
        [sys.executable, '-m', 'impact_sim_ros.cli.main', 'simulate', '--case', '9'],
        cwd=ROOT, capture_output=True, text=True, check=False, timeout=120)
    assert failed.returncode == 2
    assert failed.stderr.startswith(ERROR_PREFIX)
    assert len(failed.stderr.splitlines()) == 1
    assert failed.stdout == ''


def test_help_and_version(capsys):
    assert main(['--help']) == 0
    top = capsys.readouterr().out
    assert 'simulate' in top
    assert main(['simulate', '--help']) == 0
    text = capsys.readouterr().out
    for option in ('--case', '--params-file', '--duration', '--control', '--rate',
                   '--sample-rate', '--out', '--plot', '[s]', '[Hz]'):
        assert option in text
    assert main(['--version']) == 0
    assert capsys.readouterr().out.startswith('impact-sim ')


def test_no_command_is_one_line_usage_error(capsys):
    assert main([]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith('impact-sim: error: ')
    assert len(captured.err.splitlines()) == 1


def _write(path, text):
    path.write_text(text, encoding='utf-8')
    return str(path)


def _case3_with(tmp_path, old, new):
    text = open(os.path.join(CONFIG_DIR, 'case3.yaml'), encoding='utf-8').read()
    assert old in text
    return _write(tmp_path / 'edited.yaml', text.replace(old, new, 1))


def _regular_file(tmp_path):
    return _write(tmp_path / 'regular.txt', 'not a directory\n')


# (arguments after 'simulate', text the error line must contain); a callable builds the
# arguments from tmp_path.
ERROR_CASES = {
    'case 9': (['--case', '9'], '--case'),
    'case 0': (['--case', '0'], '--case'),
    'case not a number': (['--case', 'three'], '--case'),
    'case and params file': (
        lambda d: ['--case', '3', '--params-file', os.path.join(CONFIG_DIR, 'case3.yaml')],
        'not allowed with'),
    'neither case nor params file': ([], '--case'),
    'missing params file': (
        lambda d: ['--params-file', str(d / 'missing.yaml')], 'No such file'),
    'params file is a directory': (lambda d: ['--params-file', str(d)], 'cannot read'),
    'YAML not a mapping': (
        lambda d: ['--params-file', _write(d / 'list.yaml', '- 1\n- 2\n')], 'mapping'),
    'invalid YAML': (
        lambda d: ['--params-file', _write(d / 'bad.yaml', 'plant: [1, 2\n')], 'YAML'),
    'not UTF-8': (
        lambda d: ['--params-file', str(d / 'binary.yaml')], 'UTF-8'),
    'negative m1': (
        lambda d: ['--params-file', _case3_with(d, 'm1: 1.0', 'm1: -1')], 'm1'),
    'duration 0': (['--case', '3', '--duration', '0'], '--duration'),
    'duration -1': (['--case', '3', '--duration', '-1'], '--duration'),
    'duration nan': (['--case', '3', '--duration', 'nan'], '--duration'),
    'duration inf': (['--case', '3', '--duration', 'inf'], '--duration'),
    'duration text': (['--case', '3', '--duration', 'long'], '--duration'),
    'rate 0': (['--case', '3', '--rate', '0'], '--rate'),
    'sample rate -5': (['--case', '3', '--control', 'sampled', '--sample-rate', '-5'],
                       '--sample-rate'),
    'unknown control': (['--case', '3', '--control', 'fuzzy'], '--control'),
    'delay -1': (['--case', '3', '--control', 'sampled', '--delay', '-1'],
                 '--delay: must be a whole number of ticks >= 0'),
    'delay 1.5': (['--case', '3', '--control', 'sampled', '--delay', '1.5'],
                  '--delay: must be a whole number of ticks >= 0'),
    'delay in continuous control': (['--case', '3', '--delay', '2'],
                                    '--delay 2: only with --control sampled'),
    'out under a regular file': (
        lambda d: ['--case', '3', '--out', os.path.join(_regular_file(d), 'x.csv')], '--out'),
    'out is a directory': (lambda d: ['--case', '3', '--out', str(d)], 'directory'),
    'plot under a regular file': (
        lambda d: ['--case', '3', '--plot', os.path.join(_regular_file(d), 'x', 'y.png')],
        '--plot'),
    'plot not png': (lambda d: ['--case', '3', '--plot', str(d / 'fig.pdf')], '.png'),
    'out and plot same file': (
        lambda d: ['--case', '3', '--out', str(d / 'a.png'), '--plot', str(d / 'a.png')],
        'same file'),
    'unknown option': (['--case', '3', '--speed', '2'], '--speed'),
}


@pytest.mark.parametrize('name', sorted(ERROR_CASES))
def test_error_exits_2_with_one_line(name, tmp_path, capsys):
    (tmp_path / 'binary.yaml').write_bytes(b'plant: \xff\xfe\n')
    arguments, expected_text = ERROR_CASES[name]
    if callable(arguments):
        arguments = arguments(tmp_path)
    before = sorted(os.listdir(tmp_path))
    code = main(['simulate', *arguments])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(ERROR_PREFIX)
    assert expected_text in lines[0]
    assert 'Traceback' not in captured.err
    assert captured.out == ''
    # A failed run writes nothing (the checks come before the simulation).
    assert sorted(os.listdir(tmp_path)) == before
