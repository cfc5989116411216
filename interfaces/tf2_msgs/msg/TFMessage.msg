# The transforms of /tf and /tf_static, as ROS 2's tf2_msgs defines them.
geometry_msgs/TransformStamped[] transforms
