"""oebevseg_core and msg_adapters must stay free of ROS and bag libraries."""

import json
import subprocess
import sys

CODE = """
import json, sys
import oebevseg_core, oebevseg_core.data, oebevseg_core.synth.generate, oebevseg_core.cli
import oebevseg_core.viz, oebevseg_core.data.check, oebevseg_core.models, oebevseg_core.ops
import oebevseg_core.preprocess, oebevseg_core.checkpoint, oebevseg_core.models.summary
import msg_adapters, msg_adapters.image, msg_adapters.camera_info, msg_adapters.pointcloud2
import msg_adapters.grid, msg_adapters.sync, msg_adapters.common, oebevseg_core.rig_yaml
bad = sorted(m for m in sys.modules
             if m.split('.')[0] in ('rclpy', 'rosbags', 'mcap', 'mcap_ros2')
             or m.split('.')[0].endswith('_msgs'))
print(json.dumps(bad))
"""


def test_core_and_adapters_import_no_ros():
    out = subprocess.run([sys.executable, "-c", CODE], check=True, capture_output=True,
                         text=True).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    assert loaded == [], f"ROS/bag modules loaded by the core: {loaded}"
