"""
Shared fixtures, the DDS isolation of the node tests (ros_helpers.py), the hypothesis profile.

At configure time, before any test module imports rclpy, this session gets a random
``ROS_DOMAIN_ID`` (1..101) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in ``os.environ``;
every node subprocess gets them too (``ros_helpers.node_environment``).

``launch/`` holds launch_testing tests: ``launch_test`` runs them (test_ros2_launch.py); pytest
collects them only where launch_testing's pytest plugin is, as in a ROS workspace.
"""

import importlib.util
import os

from hypothesis import settings
import pytest
import ros_helpers

# The property tests draw the same examples on every run, so a CI run is reproducible; the
# examples they once found stay pinned with @example. HYPOTHESIS_PROFILE=explore draws new
# ones (and keeps failures in .hypothesis/) to look for more.
settings.register_profile('ci', derandomize=True)
settings.register_profile('explore', derandomize=False)
settings.load_profile(os.environ.get('HYPOTHESIS_PROFILE', 'ci'))

if importlib.util.find_spec('launch_testing') is None:
    collect_ignore = ['launch']


def pytest_configure(config):
    config.ros_domain_id = ros_helpers.isolate_dds(os.environ)


def pytest_report_header(config):
    return (f'ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID")} '
            f'ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")} '
            f'AMENT_PREFIX_PATH={os.environ.get("AMENT_PREFIX_PATH")}')


@pytest.fixture(scope='session')
def ros_context():
    """``rclpy.init()`` once for the whole session, ``rclpy.shutdown()`` at its end."""
    rclpy = pytest.importorskip('rclpy')
    rclpy.init()
    yield rclpy.get_default_context()
    rclpy.try_shutdown()


@pytest.fixture
def ros(ros_context, tmp_path):
    """Yield a probe harness spun by the test's wait loops; stop every process it started."""
    harness = ros_helpers.Harness(str(tmp_path))
    try:
        yield harness
    finally:
        harness.close()
