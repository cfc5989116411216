"""nuScenes -> MCAP rosbag2 conversion, replay and offline bag evaluation."""
