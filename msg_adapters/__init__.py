"""ROS messages <-> numpy, duck-typed for rclpy and rosbags messages alike.

Imports neither rclpy nor rosbags; the message classes come in as arguments.
"""
