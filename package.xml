<?xml version="1.0"?>
<package format="3">
  <name>jfd3_ros</name>
  <version>0.1.0</version>
  <description>
    Real-time detection of small infrared UAV targets in motion-blurred thermal video on a CPU:
    the JFD3 network (feature-domain deblurring + frequency structure guidance + DEIM/D-FINE-N)
    as a ROS-free C++/Eigen engine, a nodelet, command-line tools, and its PyTorch reference.
  </description>
  <maintainer email="jfd3-maintainers@example.com">jfd3_ros maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>

  <build_depend>message_generation</build_depend>
  <exec_depend>message_runtime</exec_depend>

  <depend>roscpp</depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>visualization_msgs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>nodelet</depend>
  <depend>pluginlib</depend>
  <depend>image_transport</depend>
  <depend>cv_bridge</depend>
  <depend>image_geometry</depend>
  <depend>diagnostic_updater</depend>
  <depend>dynamic_reconfigure</depend>
  <depend>tf2</depend>
  <depend>tf2_ros</depend>
  <depend>tf2_geometry_msgs</depend>
  <depend>rosbag</depend>
  <depend>eigen</depend>
  <depend>libopencv-dev</depend>
  <depend>nlohmann-json-dev</depend>
  <!-- rosrun jfd3_ros detector; rosbag play in bag.launch and demo.launch -->
  <exec_depend>rosbash</exec_depend>

  <test_depend>rostest</test_depend>
  <test_depend>gtest</test_depend>
  <test_depend>python3-torch</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <nodelet plugin="${prefix}/nodelet_plugins.xml"/>
  </export>
</package>
