# A class hypothesis with the pose of the object under it (unstamped: the frame is the
# enclosing message's).
ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
