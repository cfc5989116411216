# One detected object: class hypotheses, its box, and an id that may tie detections of the same
# object across messages (may be empty).
std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox3D bbox
string id
