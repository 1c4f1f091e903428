<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fivebar_packing</name>
  <version>0.1.0</version>
  <description>Hybrid-drive five-bar packing cell: NSGA-II + GRA-C trajectory synthesis, crank profiles,
    JointTrajectory streaming and a CANopen CiA 402 bridge for the two crank servos.</description>
  <maintainer email="fivebar-packing@example.com">fivebar_packing maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The native motor core: a pybind11 extension that setup.py compiles with the system's C++17
       compiler (pybind11's setuptools helpers; `pip install -r requirements.txt`). -->
  <build_depend>python3-pybind11</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <exec_depend>python3-rich</exec_depend>
  <exec_depend>python3-aiohttp</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <!-- pip-only dependencies (no rosdep key in every distribution): install with
       `pip install -r requirements.txt` on a full ROS install. -->
  <exec_depend>python3-pymoo-pip</exec_depend>
  <exec_depend>python3-canopen-pip</exec_depend>
  <exec_depend>python3-ruckig-pip</exec_depend>
  <exec_depend>python3-toppra-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
