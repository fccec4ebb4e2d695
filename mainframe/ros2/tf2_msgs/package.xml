<?xml version="1.0"?>
<!-- tf2_msgs with only TFMessage (the upstream definition): /tf needs it and the registry's ROS 2
     wheels do not carry it. A ROS 2 installation's own tf2_msgs is the same type on the wire. -->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.0.0</version>
  <description>tf2_msgs/TFMessage, built by mainframe/ros2/msgs_build.py for the udssc ROS 2 bridge</description>
  <maintainer email="udssc@example.com">udssc</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export><build_type>ament_cmake</build_type></export>
</package>
