<?xml version="1.0"?>
<package format="3">
  <name>vision_msgs</name>
  <version>4.1.1</version>
  <description>The 3-D detection messages of vision_msgs (Detection3DArray and what it holds),
    field for field as vision_msgs 4.1.1 defines them, for a ROS 2 from PyPI wheels that lacks
    vision_msgs (built by oebevseg_ros/build_interfaces.py; a ROS install's own vision_msgs is
    used instead).</description>
  <maintainer email="oebevseg@users.noreply.github.com">OE-BevSeg ROS developers</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
