"""Setup script of the ament_python package impact_sim_ros (colcon and pip both use it)."""

from glob import glob
import os
import subprocess
import sys

from setuptools import find_packages, setup
from setuptools.command.install import install

package_name = 'impact_sim_ros'


def _share_files(directory, pattern='*'):
    """Return the regular files in ``directory`` matching ``pattern`` ([] if none or missing)."""
    return sorted(path for path in glob(os.path.join(directory, pattern)) if os.path.isfile(path))


data_files = [
    ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
    ('share/' + package_name, ['package.xml']),
]
for directory, patterns in (('config', ('*.yaml', '*.json')), ('launch', ('*',))):
    files = sorted(path for pattern in patterns for path in _share_files(directory, pattern))
    if files:
        data_files.append((os.path.join('share', package_name, directory), files))


class InstallWithKernelCache(install):
    """``install``, then compile the integrator kernel into the installed package's cache."""

    def run(self):
        super().run()
        # colcon installs this way: without the cache each node would compile the kernel at its
        # first start (a minute). Best effort: a failure here costs that minute, not the build.
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            path for path in (self.install_lib, os.environ.get('PYTHONPATH')) if path))
        result = subprocess.run([sys.executable, '-m', 'impact_sim_ros.model.integrate.warm'],
                                cwd=self.install_lib, env=env, check=False)
        if result.returncode != 0:
            print('warning: the integrator kernel was not compiled at install; the first start '
                  'of a node compiles it', file=sys.stderr)


console_scripts = [
    # Offline command-line front end (no ROS needed at run time).
    'impact-sim = impact_sim_ros.cli.main:main',
    # ROS 2 executables: `ros2 run impact_sim_ros <name>` finds them in lib/impact_sim_ros/.
    'plant = impact_sim_ros.ros.entry:plant',
    'controller = impact_sim_ros.ros.entry:controller',
    'recorder = impact_sim_ros.ros.entry:recorder',
    'scene = impact_sim_ros.ros.entry:scene',
    'bridge = impact_sim_ros.ros.entry:bridge',
]

setup(
    name=package_name,
    version='0.1.0',
    # As the ament_python template, plus benchmarks/ (scripts, never a package to install).
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    data_files=data_files,
    # Only the pure-Python dependencies: the ROS 2 ones (rclpy, the message packages) come from
    # the ROS installation or from requirements/ros-jazzy.txt, never from this list.
    install_requires=[
        'setuptools',
        'numpy',
        'scipy',
        'mcap',
        'mcap-ros2-support',
        'matplotlib',
        'pyyaml',
        # impact-sim sweep: the grid on a Dask cluster, and its progress bar.
        'dask',
        'distributed',
        'tqdm',
        # The compiled integrator kernel.
        'numba',
        # The Foxglove WebSocket bridge of the live view.
        'foxglove-sdk',
    ],
    zip_safe=True,
    maintainer='impact_sim_ros maintainers',
    maintainer_email='maintainers@users.noreply.example',
    description='Simulation of a robot manipulator striking a deformable wall, with ROS 2 nodes.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': console_scripts,
    },
    cmdclass={'install': InstallWithKernelCache},
)
