# The objects detected in one frame.
std_msgs/Header header
Detection3D[] detections
