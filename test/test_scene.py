"""The live view's content without ROS: shapes, energy row and frame clock (analysis.scene)."""

import math

from impact_sim_ros.analysis.scene import (
    ARROW_SIZE, energy_row, FrameClock, MANIPULATOR_SIZE, scene_shapes, WALL_SIZE)
from impact_sim_ros.contract import ENERGY_FIELDS, MARKER_NAMESPACES
from impact_sim_ros.errors import ParameterError
from impact_sim_ros.model.dynamics import contact_force
from impact_sim_ros.model.lyapunov import dissipation, lyapunov
from impact_sim_ros.model.scenario import preset
import pytest

FIELD = {name: index for index, name in enumerate(ENERGY_FIELDS)}


def _shapes(x1, x2, fw, xd=0.0, scale=0.01):
    return {shape.ns: shape for shape in scene_shapes(x1, x2, fw, xd, scale)}


def test_bodies_sit_at_their_positions_along_x():
    shapes = _shapes(-0.07, 0.002, 0.0, xd=0.3)
    assert list(shapes) == list(MARKER_NAMESPACES)
    manipulator, wall = shapes['manipulator'], shapes['wall']
    # The manipulator's +x face is its end at x1, the wall's -x face its surface at x2.
    assert manipulator.center[0] + 0.5 * MANIPULATOR_SIZE[0] == pytest.approx(-0.07, abs=1e-15)
    assert wall.center[0] - 0.5 * WALL_SIZE[0] == pytest.approx(0.002, abs=1e-15)
    assert manipulator.center[1:] == wall.center[1:] == (0.0, 0.0)
    assert shapes['wall_rest'].center == (0.0, 0.0, 0.0)
    assert shapes['set_point'].center == (0.3, 0.0, 0.0)
    colors = [shape.color for shape in shapes.values()]
    assert len(set(colors)) == len(colors)


def test_the_arrow_is_force_scale_times_fw_long_from_the_wall_surface():
    arrow = _shapes(0.011, 0.001, 12.5, scale=0.004)['contact_force']
    assert arrow.kind == 'arrow' and arrow.shown
    start, end = arrow.points
    assert start == (0.001, 0.0, 0.0)
    assert end[0] - start[0] == pytest.approx(0.004 * 12.5, rel=1e-12)
    assert end[1:] == (0.0, 0.0)
    assert arrow.size == ARROW_SIZE


def test_the_arrow_is_deleted_without_contact_force():
    assert not _shapes(-0.05, 0.0, 0.0)['contact_force'].shown


@pytest.mark.parametrize('state', [(-0.1, 0.0, 0.0, 0.0), (0.004, 0.3, 0.001, -0.2),
                                   (0.004, -2.0, 0.001, 15.0), (0.31, 0.0, 0.01, 0.0)])
def test_energy_row_is_v_and_its_dissipation_terms(state):
    scenario = preset(5)
    plant, gains = scenario.plant, scenario.gains
    fw = float(contact_force(*state, plant))
    row = energy_row(1_234_000_000, state, fw, plant, gains)
    assert len(row) == len(ENERGY_FIELDS)
    x1, v1, x2, v2 = state
    u, du = x1 - x2, v1 - v2
    contact = (u >= 0.0) and (1.0 + plant.p * du >= 0.0)
    assert row[FIELD['t']] == 1.234
    assert row[FIELD['V']] == lyapunov(x1, v1, x2, v2, contact, plant, gains)
    assert row[FIELD['log10_V']] == pytest.approx(math.log10(row[FIELD['V']]), rel=1e-15)
    terms = dissipation(v1, v2, u, du, fw, contact, plant, gains)
    assert row[FIELD['damping_manipulator']] == terms.damping_manipulator
    assert row[FIELD['damping_wall']] == terms.damping_wall
    assert row[FIELD['contact_loss']] == terms.contact_loss
    assert row[FIELD['impact_control']] == terms.impact_control
    assert row[FIELD['dV_dt']] == pytest.approx(-float(terms.total), rel=1e-15, abs=0.0)
    assert row[FIELD['contact']] == float(contact)
    assert row[FIELD['fw']] == fw


def test_velocity_ended_contact_is_noncontact():
    # u > 0 but u' < -1/p: (7) says noncontact, and the Hertz term is out of V.
    scenario = preset(2)  # p = 1 s/m
    row = energy_row(0, (0.001, -2.0, 0.0, 0.0), 0.0, scenario.plant, scenario.gains)
    assert row[FIELD['contact']] == 0.0
    assert row[FIELD['contact_loss']] == 0.0


def test_frames_are_the_first_states_at_each_multiple_of_the_period():
    clock = FrameClock(30.0)
    stamps = range(0, 2_000_000_001, 1_000_000)  # 1 kHz for 2 s
    shown = [stamp for stamp in stamps if clock.due(stamp)]
    # Frame k is the first state stamped >= k/30 s: 0, 34 ms, 67 ms, 100 ms, ..., 2 s.
    assert len(shown) == 61
    assert shown[:4] == [0, 34_000_000, 67_000_000, 100_000_000]
    assert all(stamp >= k * 1e9 / 30.0 for k, stamp in enumerate(shown))
    assert all(stamp - 1_000_000 < k * 1e9 / 30.0 for k, stamp in enumerate(shown))


def test_a_state_seen_twice_is_one_frame_and_a_reset_starts_again():
    clock = FrameClock(10.0)
    assert clock.due(0) and not clock.due(0)
    assert not clock.due(99_000_000) and clock.due(100_000_000)
    assert clock.due(0)  # the plant was reset: time starts again


def test_a_new_rate_counts_from_the_last_frame_shown():
    clock = FrameClock(10.0)
    assert clock.due(0)
    clock.set_rate(100.0)
    assert not clock.due(9_000_000) and clock.due(10_000_000)


@pytest.mark.parametrize('rate', [0.0, -1.0, math.inf, math.nan])
def test_a_rate_that_is_not_positive_and_finite_is_refused(rate):
    with pytest.raises(ParameterError, match='display_rate'):
        FrameClock(rate)
