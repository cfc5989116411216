# A box: its centre's position and orientation, and its full extent along its own axes (m).
geometry_msgs/Pose center
geometry_msgs/Vector3 size
