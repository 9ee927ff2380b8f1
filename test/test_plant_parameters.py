"""The plant node's parameter table and its rules, without a node (``ros.plant_parameters``)."""

from impact_sim_ros.contract import LOOP_QOS, MAX_DELAY_TICKS
from impact_sim_ros.ros.parameters import check_value, descriptor
from impact_sim_ros.ros.plant_parameters import plant_problem, SPECS
import pytest


def _values(**changes):
    values = {name: spec.default for name, spec in SPECS.items()}
    values.update(changes)
    return values


def test_the_delay_is_a_read_only_whole_number_of_ticks_with_its_symbol_and_range():
    spec = SPECS['delay_ticks']
    assert spec.default == 0 and spec.read_only
    described = descriptor(spec)
    assert described.read_only
    assert '(d in the paper) [ticks]' in described.description
    assert f'0 to {MAX_DELAY_TICKS}' in described.description
    (bounds,) = described.integer_range
    assert (bounds.from_value, bounds.to_value, bounds.step) == (0, MAX_DELAY_TICKS, 1)
    # The d + 1 states that wait for their answers fit the loop topics' queues.
    assert MAX_DELAY_TICKS + 1 == LOOP_QOS.depth


@pytest.mark.parametrize('value, reason', [
    (0, None), (3, None), (MAX_DELAY_TICKS, None),
    (-1, f'delay_ticks = -1 must be in 0..{MAX_DELAY_TICKS}'),
    (MAX_DELAY_TICKS + 1, f'delay_ticks = {MAX_DELAY_TICKS + 1} must be in 0..{MAX_DELAY_TICKS}'),
])
def test_the_delay_rule_names_the_field_and_the_range(value, reason):
    assert check_value(SPECS['delay_ticks'], value) == reason


@pytest.mark.parametrize('mode, delay, problem', [
    ('lockstep', 0, None), ('lockstep', 5, None), ('realtime', 0, None),
    ('realtime', 2, "delay_ticks = 2 needs mode lockstep (mode is realtime: a realtime loop's "
                    'delay is measured, not set)'),
])
def test_a_delay_needs_the_lockstep_mode(mode, delay, problem):
    assert plant_problem(_values(mode=mode, delay_ticks=delay)) == problem
