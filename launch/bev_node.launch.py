"""Launch bev_node with the package's parameter file (the launch package is not installable
here, so this file is unchecked by the tests; `ros2 run` with --params-file is checked).

    ros2 launch oebevseg_ros bev_node.launch.py params:=/path/to/bev_node.param.yaml
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    default = Path(get_package_share_directory("oebevseg_ros")) / "config" / \
        "bev_node.param.yaml"
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value=str(default),
                              description="bev_node parameter file"),
        Node(package="oebevseg_ros", executable="bev_node", name="bev_node", output="screen",
             parameters=[LaunchConfiguration("params")]),
    ])
