"""The ROS 2 side and the top floor: the node, bag replay and recording, the DDS profile, and
the `oebevseg` command line with the demo. Only this package imports rclpy."""
