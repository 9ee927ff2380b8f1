<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>impact_sim_ros</name>
  <version>0.1.0</version>
  <description>
    Simulation of a robot manipulator striking a deformable wall (Hertz contact with
    hysteresis) under PD / force control, as an offline core, a CLI and ROS 2 nodes.
  </description>
  <maintainer email="maintainers@users.noreply.example">impact_sim_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <!-- impact-sim sweep also needs dask and distributed (setup.py, requirements/dev.txt): rosdep
       has no key for them (rosdistro's rosdep/python.yaml lists no python3-dask or
       python3-distributed), so they come from pip: `pip install dask distributed`. -->
  <!-- The bridge (ros2 run impact_sim_ros bridge; impact-sim run with its view option) needs the Python
       foxglove-sdk from PyPI (setup.py, requirements/dev.txt): `pip install foxglove-sdk`. -->

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
