"""The rclpy side of OE-BevSeg (the live node). Only this package imports rclpy."""
