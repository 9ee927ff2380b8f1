"""The figure helpers of impact_sim_ros.plotting.figures, with hand-built arrays."""

from dataclasses import dataclass
import struct
import warnings

from impact_sim_ros.model.scenario import preset
from impact_sim_ros.plotting import figures as plotting
import numpy as np
import pytest

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def png_size(path):
    """
    Read a PNG file's width and height [px] from its IHDR chunk.

    Also checks the signature, so a file that is not a PNG fails here.

    """
    with open(path, 'rb') as stream:
        head = stream.read(24)
    assert head[:8] == PNG_SIGNATURE, f'{path} is not a PNG file'
    assert head[12:16] == b'IHDR'
    return struct.unpack('>II', head[16:24])


@dataclass(frozen=True)
class FakeInterval:
    start: float
    end: float
    ongoing: bool = False


@dataclass(frozen=True)
class FakeResult:
    """Has the attributes of a SimulationResult that plot_result reads."""

    t: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    fw: np.ndarray
    V: np.ndarray
    contact_intervals: tuple
    scenario: object
    control: str = 'continuous'
    sample_rate: float = None


def bouncing(n=2001, duration=2.0):
    """Arrays that look like a few decaying impacts (not a solution of the model)."""
    t = np.linspace(0.0, duration, n)
    x1 = -0.1 * np.cos(8.0 * t) * np.exp(-t)
    x2 = 0.01 * np.maximum(x1, 0.0)
    u = x1 - x2
    fw = 1.0e4 * np.maximum(u, 0.0) ** 1.5
    V = 25.0 * x1 ** 2 + 1.0e-3
    contact = u > 0.0
    return t, x1, x2, fw, V, contact


@pytest.fixture
def no_warnings():
    """Turn every warning into an error inside the test."""
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        yield


def test_plot_arrays_writes_png_of_expected_size(tmp_path, no_warnings):
    t, x1, x2, fw, V, contact = bouncing()
    intervals = plotting.intervals_from_flags(t, contact)
    path = tmp_path / 'deep' / 'dir' / 'figure.png'
    plotting.plot_arrays(path, t, x1, x2, fw, V, intervals, title='hand-built')
    assert png_size(path) == (1200, 900)


def test_figure_has_three_panels_sharing_time(no_warnings):
    t, x1, x2, fw, V, contact = bouncing()
    figure = plotting.figure_from_arrays(t, x1, x2, fw, V, [(0.1, 0.3)], title='x')
    axes = figure.get_axes()
    assert len(axes) == 3
    assert [ax.get_ylabel() for ax in axes] == ['x [m]', 'fw [N]', 'V [J] (log)']
    assert axes[2].get_yscale() == 'log'
    assert axes[0].get_xlim() == pytest.approx((0.0, 2.0))
    assert axes[1].get_shared_x_axes().joined(axes[0], axes[2])
    legend = [text.get_text() for text in axes[0].get_legend().get_texts()]
    assert legend == ['x1 (manipulator)', 'x2 (wall)', 'contact']


def test_contact_shaded_in_every_panel(no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    intervals = [FakeInterval(0.2, 0.4), (0.9, 1.1), FakeInterval(1.8, 2.0, True)]
    figure = plotting.figure_from_arrays(t, x1, x2, fw, V, intervals)
    for ax in figure.get_axes():
        # axvspan adds one patch per interval.
        assert len(ax.patches) == 3


def test_non_positive_v_is_masked_without_warnings(tmp_path, no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    V = V.copy()
    V[100:200] = 0.0
    V[300] = -1.0
    V[400] = np.nan
    figure = plotting.figure_from_arrays(t, x1, x2, fw, V)
    line = figure.get_axes()[2].get_lines()[0]
    shown = np.asarray(line.get_ydata(), dtype=float)
    assert np.all(np.isnan(shown[100:200]))
    assert np.isnan(shown[300]) and np.isnan(shown[400])
    assert np.all(shown[np.isfinite(shown)] > 0.0)
    plotting.save_png(figure, tmp_path / 'masked.png')
    assert png_size(tmp_path / 'masked.png') == (1200, 900)


def test_all_zero_v_gives_empty_log_panel(tmp_path, no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    path = tmp_path / 'zero.png'
    plotting.plot_arrays(path, t, x1, x2, fw, np.zeros_like(V))
    assert png_size(path) == (1200, 900)


def test_constant_v_spans_two_decades(no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    conserved = 0.25 * (1.0 + 1e-9 * np.sin(t))
    figure = plotting.figure_from_arrays(t, x1, x2, fw, conserved)
    low, high = figure.get_axes()[2].get_ylim()
    assert high / low == pytest.approx(100.0)
    assert low < 0.25 < high


def test_extra_panels_are_stacked_below(tmp_path, no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    dV = np.gradient(V, t)
    panels = [plotting.Panel('dV/dt [W]', [('dV/dt', dV)]),
              plotting.Panel('-dV/dt [W]', [('', -dV)], yscale='log')]
    path = tmp_path / 'extra.png'
    plotting.plot_arrays(path, t, x1, x2, fw, V, extra_panels=panels)
    assert png_size(path) == (1200, 1500)
    figure = plotting.figure_from_arrays(t, x1, x2, fw, V, extra_panels=panels)
    axes = figure.get_axes()
    assert [ax.get_ylabel() for ax in axes[3:]] == ['dV/dt [W]', '-dV/dt [W]']
    assert axes[4].get_yscale() == 'log'


def test_a_panel_note_is_a_text_box(no_warnings):
    t, x1, x2, fw, V, _ = bouncing()
    panels = [plotting.Panel('energy [J]', [('a', np.cumsum(V)), ('b', V)],
                             note='verdict degraded\nhold share 0.85'),
              plotting.Panel('dV/dt [W]', [('dV/dt', np.gradient(V, t))])]
    figure = plotting.figure_from_arrays(t, x1, x2, fw, V, extra_panels=panels)
    axes = figure.get_axes()
    texts = [text for text in axes[3].texts if text.get_text()]
    assert [text.get_text() for text in texts] == ['verdict degraded\nhold share 0.85']
    assert texts[0].get_bbox_patch() is not None
    assert not [text for text in axes[4].texts if text.get_text()]


def test_plot_result_titles_scenario_and_control(tmp_path, no_warnings):
    t, x1, x2, fw, V, contact = bouncing()
    result = FakeResult(t=t, x1=x1, x2=x2, fw=fw, V=V,
                        contact_intervals=(FakeInterval(0.1, 0.2),),
                        scenario=preset(3), control='sampled', sample_rate=250.0)
    title = plotting.default_title(result)
    assert title.startswith('case3: sampled control at 250 Hz')
    assert 'Kp=15' in title and 'p=0.1' in title
    path = tmp_path / 'result.png'
    plotting.plot_result(result, path)
    assert png_size(path) == (1200, 900)


def test_intervals_from_flags():
    t = np.arange(8) * 0.5
    flags = [True, True, False, False, True, False, True, True]
    assert plotting.intervals_from_flags(t, flags) == [(0.0, 0.5), (2.0, 2.0), (3.0, 3.5)]
    assert plotting.intervals_from_flags(t, np.zeros(8, bool)) == []


def test_interval_bounds_accepts_objects_and_pairs():
    bounds = plotting.interval_bounds([FakeInterval(1, 2), (3, 4.5)])
    assert bounds == [(1.0, 2.0), (3.0, 4.5)]


@pytest.mark.parametrize('bad', ['x1', 'V'])
def test_length_mismatch_is_value_error(bad):
    t, x1, x2, fw, V, _ = bouncing()
    arrays = {'x1': x1, 'x2': x2, 'fw': fw, 'V': V}
    arrays[bad] = arrays[bad][:-1]
    with pytest.raises(ValueError, match=bad):
        plotting.figure_from_arrays(t, **arrays)


def test_panel_rejects_unknown_scale():
    with pytest.raises(ValueError, match='yscale'):
        plotting.Panel('y', [('a', [1.0])], yscale='symlog')


def test_paper_figure_has_positions_and_force_only(no_warnings):
    t, x1, x2, fw, _, contact = bouncing()
    figure = plotting.paper_figure(t, x1, x2, fw, plotting.intervals_from_flags(t, contact))
    axes = figure.get_axes()
    assert [ax.get_ylabel() for ax in axes] == ['x [m]', 'fw [N]']
    assert axes[1].get_xlim() == pytest.approx((0.0, 2.0))
    assert all(len(ax.patches) > 0 for ax in axes)


@dataclass(frozen=True)
class FakeRun:
    """Has the attributes of a reproduction.CaseRun that plot_case_figure reads."""

    case: int
    figure: int
    result: FakeResult


def test_case_figure_is_small_and_the_same_bytes_twice(tmp_path, no_warnings):
    t, x1, x2, fw, V, contact = bouncing()
    result = FakeResult(t=t, x1=x1, x2=x2, fw=fw, V=V,
                        contact_intervals=tuple(plotting.intervals_from_flags(t, contact)),
                        scenario=preset(3))
    paths = [tmp_path / 'a' / 'fig4-case3.png', tmp_path / 'b' / 'fig4-case3.png']
    for path in paths:
        plotting.plot_case_figure(FakeRun(case=3, figure=4, result=result), path)
    assert png_size(paths[0]) == (1200, 600)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert b'Software' not in paths[0].read_bytes()
