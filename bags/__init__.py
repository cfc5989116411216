"""nuScenes -> MCAP rosbag2 conversion, bag reading, and offline bag evaluation (eval-bag)."""
