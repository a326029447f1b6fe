<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lipo_ros</name>
  <version>0.1.0</version>
  <description>
    LiPo action-chunk smoothing for ROS 2: blends consecutive learned-policy action chunks,
    removes jerk with a bounded quadratic program, and streams a C2 quintic trajectory at
    400 Hz to a joint trajectory or forward position controller.
  </description>
  <maintainer email="maintainers@lipo-ros.dev">lipo_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Only for launch/lipo.launch.py on a full ROS install. -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!--
    OSQP (the QP solver, 1.x API) has no rosdep key, so rosdep cannot install it.
    On a ROS system install it with pip into the Python that runs the nodes:
      pip install "osqp>=1.0,<2"
    (Ubuntu 24.04's system Python needs pip's break-system-packages option or a venv;
    see README.md).
  -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
