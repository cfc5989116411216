"""Launch bev_node (or, with ``managed:=true``, the lifecycle node bev_managed_node) with the
package's parameter file and the arguments a robot's bring-up sets.

    ros2 launch oebevseg_ros bev_node.launch.py namespace:=perception \\
        checkpoint:=/models/my.pt extrinsics_source:=tf device:=cuda

The node subscribes ``~/input/*`` and publishes ``~/output/*``. By default its inputs are
remapped to the topics `oebevseg convert` writes (``/CAM_FRONT/image_rect_compressed``,
``/LIDAR_TOP``, ... for the cameras and radars the parameter file lists);
``converted_topics:=false`` leaves them for your own remappings (``remaps:=FROM:=TO;...``).
Every argument but ``params``, ``namespace``, ``managed``, ``converted_topics`` and ``remaps``
overrides that parameter of the file when it is not empty.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node

from launch import LaunchDescription
from oebevseg_ros.remaps import converted_bag_remaps

# (argument, description); each, when given, sets the node parameter of the same name.
OVERRIDES = (
    ("checkpoint", "checkpoint (.pt) or exported model (.onnx), a file or "
                   "package://<package>/<path> (default: the file's)"),
    ("backend", "pytorch, onnxruntime or auto (by the model's suffix)"),
    ("extrinsics_source", "tf (/tf_static) or rig (rig_calibration)"),
    ("rig_calibration", "rig YAML, for extrinsics_source rig"),
    ("ego_motion_source", "tf, odom or none"),
    ("device", "cpu, cuda or cuda:N"),
)


def _node(context):
    value = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    overrides = {name: value(name) for name, _ in OVERRIDES}
    remaps = converted_bag_remaps(value("params")) \
        if value("converted_topics").lower() in ("true", "1") else []
    remaps += [r for r in value("remaps").split(";") if r.strip()]
    args = dict(package="oebevseg_ros", name="bev_node", namespace=value("namespace"),
                output="screen", parameters=[value("params"),
                                             {k: v for k, v in overrides.items() if v}],
                remappings=[tuple(r.split(":=", 1)) for r in remaps])
    if value("managed").lower() in ("true", "1"):
        return [LifecycleNode(executable="bev_managed_node", **args)]
    return [Node(executable="bev_node", **args)]


def generate_launch_description() -> LaunchDescription:
    default = Path(get_package_share_directory("oebevseg_ros")) / "config" / \
        "bev_node.param.yaml"
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value=str(default),
                              description="bev_node parameter file"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the node and its outputs"),
        DeclareLaunchArgument("managed", default_value="false",
                              description="true: the lifecycle node bev_managed_node, for a "
                                          "lifecycle manager to configure and activate"),
        DeclareLaunchArgument("converted_topics", default_value="true",
                              description="remap ~/input/* to the topics `oebevseg convert` "
                                          "writes; false: leave them to `remaps`"),
        DeclareLaunchArgument("remaps", default_value="",
                              description="more remappings, FROM:=TO;FROM:=TO (e.g. "
                                          "~/input/pointcloud:=/sensing/lidar/top/points)"),
        *(DeclareLaunchArgument(name, default_value="", description=text)
          for name, text in OVERRIDES),
        OpaqueFunction(function=_node),
    ])
