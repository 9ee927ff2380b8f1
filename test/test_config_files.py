"""The shipped parameter files config/caseN.yaml are Table 1's presets."""

import glob
import os

from impact_sim_ros.model.scenario import CASES, load_scenario, preset
import pytest

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config')


def test_one_file_per_case():
    paths = glob.glob(os.path.join(CONFIG_DIR, '*.yaml'))
    names = sorted(os.path.basename(path) for path in paths)
    assert names == sorted(f'case{case}.yaml' for case in CASES)


@pytest.mark.parametrize('case', CASES)
def test_config_file_is_preset(case):
    path = os.path.join(CONFIG_DIR, f'case{case}.yaml')
    loaded = load_scenario(path)
    expected = preset(case)
    assert loaded.plant == expected.plant
    assert loaded.gains == expected.gains
    assert loaded.initial == expected.initial
    assert loaded.name == f'case{case}'
