"""The live runtime, free of ROS: one loop from time-ordered messages to frames and
predictions (sync, sweep history, ego poses, frame building), the node's thread-safe pipeline
and threads around it, and the model processes with their shared memory."""
