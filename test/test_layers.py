"""
The layering of doc/ARCHITECTURE.md: which package may import which, and where rclpy may be.

Two checks. A static one reads every module's imports (function-local ones included) and holds
each layer to what it may import. A dynamic one imports every ROS-free module in a fresh
interpreter in which rclpy and the ROS message packages cannot be imported at all.
"""

import ast
import pathlib
import subprocess
import sys
from typing import Dict, List, Set

import pytest

PACKAGE = 'impact_sim_ros'
ROOT = pathlib.Path(__file__).resolve().parent.parent / PACKAGE
# What each layer may import of the package, besides itself.
ALLOWED: Dict[str, Set[str]] = {
    'contract': set(),
    'errors': set(),
    'signals': set(),
    'lazy': set(),
    'model': {'contract', 'errors'},
    'bag': {'contract', 'errors', 'lazy'},
    'analysis': {'contract', 'errors', 'model', 'bag'},
    'sweeps': {'contract', 'errors', 'signals', 'model', 'analysis', 'bag'},
    'plotting': {'contract', 'errors', 'model', 'analysis', 'sweeps'},
    'ros': {'contract', 'errors', 'signals', 'model', 'analysis', 'bag'},
    'orchestration': {'contract', 'errors', 'signals', 'model', 'analysis', 'bag', 'ros'},
    'cli': {'contract', 'errors', 'signals', 'model', 'analysis', 'bag', 'ros', 'orchestration',
            'sweeps', 'plotting'},
}
ROS_FREE = ('contract', 'errors', 'signals', 'lazy', 'model', 'bag', 'analysis', 'sweeps',
            'plotting')
ROS_PACKAGES = ('rclpy', 'rcl_interfaces', 'sensor_msgs', 'geometry_msgs', 'std_msgs',
                'std_srvs', 'diagnostic_msgs', 'rosgraph_msgs', 'builtin_interfaces',
                'visualization_msgs', 'launch', 'launch_ros', 'ament_index_python')
BLOCKER = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED:
            raise ImportError(f'{{name}} is blocked: this layer must not import ROS')
sys.meta_path.insert(0, Blocker())
import importlib
for module in {modules!r}:
    importlib.import_module(module)
leaked = sorted(name for name in sys.modules if name.split('.')[0] in BLOCKED)
assert not leaked, leaked
print('imported', len({modules!r}))
"""


def _layer(path: pathlib.Path) -> str:
    return path.relative_to(ROOT).parts[0].removesuffix('.py')


def _module(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def _sources() -> List[pathlib.Path]:
    return sorted(path for path in ROOT.rglob('*.py') if path != ROOT / '__init__.py')


def _imports(path: pathlib.Path) -> List[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            if node.module == PACKAGE:
                names.extend(f'{PACKAGE}.{alias.name}' for alias in node.names)
    return names


def test_every_module_belongs_to_a_known_layer():
    assert {_layer(path) for path in _sources()} <= set(ALLOWED)


@pytest.mark.parametrize('path', _sources(), ids=lambda path: _module(path))
def test_a_module_imports_only_the_layers_below_it(path):
    layer = _layer(path)
    allowed = ALLOWED[layer] | {layer}
    used = {name.split('.')[1] for name in _imports(path)
            if name.startswith(PACKAGE + '.')}
    assert used <= allowed, f'{_module(path)} ({layer}) imports {sorted(used - allowed)}'
    if layer in ROS_FREE:
        ros = sorted(name for name in _imports(path) if name.split('.')[0] in ROS_PACKAGES)
        assert not ros, f'{_module(path)} imports {ros}'


def test_the_ros_free_layers_import_without_ros():
    modules = [_module(path) for path in _sources() if _layer(path) in ROS_FREE]
    assert len(modules) > 20
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER.format(blocked=ROS_PACKAGES, modules=modules)],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f'imported {len(modules)}'


def test_the_blocker_itself_refuses_rclpy():
    """Without this, a blocker that blocked nothing would pass the test above."""
    result = subprocess.run(
        [sys.executable, '-c', BLOCKER.format(blocked=ROS_PACKAGES,
                                              modules=['impact_sim_ros.ros.messages'])],
        capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert 'is blocked: this layer must not import ROS' in result.stderr
