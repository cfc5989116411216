"""Topic names: the ones the converter writes and eval-bag reads by default, the node's own
(``~/input/*``, ``~/output/*``: docs/node.md's topic table), and ``LiveTopics``, the input
topics by role."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from msg_adapters.outputs import OUTPUTS
from oebevseg_core.types import CAMERA_ORDER, RADAR_CHANNELS

GT_TOPIC = "/gt/vehicle_grid"
GT_OBJECTS_TOPIC = "/gt/objects"  # the keyframe's vehicle boxes (vision_msgs/Detection3DArray)
ODOM_TOPIC = "/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
LIDAR_TOPIC = "/LIDAR_TOP"
# The node's outputs (msg_adapters.outputs.OUTPUTS), private names as Autoware's perception
# nodes have them (~/output/<name>), ...
OUTPUT_TOPICS = {name: f"~/output/{name}" for name in OUTPUTS}
# ... and as they resolve for the node under its default name (eval-bag's output bag too).
NODE_NAME = "bev_node"
OUTPUTS_OF_NODE = {name: t.replace("~", f"/{NODE_NAME}") for name, t in OUTPUT_TOPICS.items()}
GRID_OUT, HEATMAP_OUT, OBJECTS_OUT, DETECTIONS_OUT, FRAME_STATUS_OUT = (
    OUTPUTS_OF_NODE[n] for n in ("vehicle_grid", "center_heatmap", "objects", "detections",
                                 "frame_status"))
IMAGE_TOPIC = "/{camera}/image_rect_compressed"
RAW_IMAGE_TOPIC = "/{camera}/image_rect"  # image_transport's raw base topic
INFO_TOPIC = "/{camera}/camera_info"
RADAR_TOPIC = "/{radar}"


# The node's inputs, private as well (~/input/*); image_transport's convention: the raw
# base topic ``image``, the compressed one under it.
POINTCLOUD_INPUT = "~/input/pointcloud"
ODOMETRY_INPUT = "~/input/odometry"
TRANSPORTS = ("compressed", "raw")


def image_input(cam: str, transport: str = "compressed") -> str:
    return f"~/input/{cam}/image" + ("/compressed" if transport == "compressed" else "")


def info_input(cam: str) -> str:
    return f"~/input/{cam}/camera_info"


def radar_input(name: str) -> str:
    return f"~/input/radar/{name}"


def bag_remaps(cameras: Iterable[str] = CAMERA_ORDER, radars: Iterable[str] = RADAR_CHANNELS
               ) -> list[tuple[str, str]]:
    """(the node's input, the topic `oebevseg convert` writes for it) for ``cameras`` and
    ``radars``, both image transports: the launch file's default remappings, and what
    `oebevseg replay --to-node` publishes the other way round."""
    pairs = []
    for cam in cameras:
        pairs += [(image_input(cam, "compressed"), image_topic(cam)),
                  (image_input(cam, "raw"), RAW_IMAGE_TOPIC.format(camera=cam)),
                  (info_input(cam), info_topic(cam))]
    pairs += [(POINTCLOUD_INPUT, LIDAR_TOPIC), (ODOMETRY_INPUT, ODOM_TOPIC)]
    return pairs + [(radar_input(ch), radar_topic(ch)) for ch in radars]


def image_topic(cam: str) -> str:
    return IMAGE_TOPIC.format(camera=cam)


def info_topic(cam: str) -> str:
    return INFO_TOPIC.format(camera=cam)


def radar_topic(channel: str) -> str:
    return RADAR_TOPIC.format(radar=channel)


RADAR_TOPICS = tuple(radar_topic(ch) for ch in RADAR_CHANNELS)


@dataclass(frozen=True)
class BagLayout:
    """Where a recorded bag holds each input (eval-bag's --cameras, --camera-topic, ...): the
    converter's names by default, a robot's own otherwise."""

    cameras: tuple[str, ...] = CAMERA_ORDER  # in the model's slot order
    camera: str = IMAGE_TOPIC  # {camera}: the camera's name
    camera_info: str = INFO_TOPIC
    lidar: str = LIDAR_TOPIC  # the keyframes' reference

    def __post_init__(self) -> None:
        for name in ("camera", "camera_info"):
            pattern = getattr(self, name)
            if "{camera}" not in pattern:
                raise ValueError(f"the {name.replace('_', ' ')} topic {pattern!r} needs "
                                 "{camera}, which stands for each camera's name")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names, got {list(self.cameras)}")


@dataclass
class LiveTopics:
    """Input topic names by role."""

    images: dict[str, str]  # camera -> image topic
    infos: dict[str, str]  # camera -> camera_info topic
    lidar: str | None = None
    radars: dict[str, str] = field(default_factory=dict)  # channel -> topic
    odom: str | None = None
    tf: str | None = None  # tf2_msgs/TFMessage: dynamic transforms (ego motion)
    tf_static: str | None = None  # tf2_msgs/TFMessage: the mountings

    @classmethod
    def node_inputs(cls, cameras: Iterable[str], transport: str = "compressed",
                    lidar: bool = True, radars: Iterable[str] = (), odom: bool = False,
                    tf: bool = True, tf_static: bool = True) -> LiveTopics:
        """The node's own input names (~/input/*; /tf and /tf_static are global), unresolved:
        ``resolved`` with the node's rules gives what it subscribes."""
        cameras = tuple(cameras)
        return cls(images={c: image_input(c, transport) for c in cameras},
                   infos={c: info_input(c) for c in cameras},
                   lidar=POINTCLOUD_INPUT if lidar else None,
                   radars={r: radar_input(r) for r in radars},
                   odom=ODOMETRY_INPUT if odom else None, tf=TF_TOPIC if tf else None,
                   tf_static=TF_STATIC_TOPIC if tf_static else None)

    @classmethod
    def of(cls, camera: str = IMAGE_TOPIC, camera_info: str = INFO_TOPIC,
           lidar: str | None = LIDAR_TOPIC, radar: str = RADAR_TOPIC,
           radar_channels: Iterable[str] = (), odom: str | None = ODOM_TOPIC,
           tf: str | None = None, tf_static: str | None = None,
           cameras: Iterable[str] = CAMERA_ORDER) -> LiveTopics:
        """From name patterns (``{camera}``, ``{radar}`` stand for the channel) for
        ``cameras`` in the model's slot order; the defaults are the converter's names."""
        cameras = tuple(cameras)
        return cls(images={c: camera.format(camera=c) for c in cameras},
                   infos={c: camera_info.format(camera=c) for c in cameras},
                   lidar=lidar or None, radars={ch: radar.format(radar=ch)
                                                for ch in radar_channels},
                   odom=odom or None, tf=tf or None, tf_static=tf_static or None)

    @classmethod
    def in_bag(cls, layout: BagLayout, radar_channels: Iterable[str] = ()) -> LiveTopics:
        """The topics of a bag laid out as ``layout`` says."""
        return cls.of(camera=layout.camera, camera_info=layout.camera_info,
                      lidar=layout.lidar, radar_channels=radar_channels,
                      cameras=layout.cameras)

    def resolved(self, resolve: Callable[[str], str]) -> LiveTopics:
        """Every name through ``resolve`` (a node's remapping and namespace rules:
        ``Node.resolve_topic_name``), so that subscriptions, logs and diagnostics all say
        the topic the node really listens on."""
        def one(name: str | None) -> str | None:
            return None if name is None else resolve(name)

        return LiveTopics(images={c: resolve(t) for c, t in self.images.items()},
                          infos={c: resolve(t) for c, t in self.infos.items()},
                          lidar=one(self.lidar),
                          radars={ch: resolve(t) for ch, t in self.radars.items()},
                          odom=one(self.odom), tf=one(self.tf), tf_static=one(self.tf_static))


def missing_sensor(modality, topics: LiveTopics, rig=None, rig_name: str = "the rig",
                   radar_topics: str = "") -> str | None:
    """Why ``topics`` (and ``rig``, the calibration when given) cannot feed a model of
    ``modality``: a LiDAR or radar model without its sensor's mounting or topic. One text
    for the node's start and eval-bag's bags (``radar_topics``: which topics would have
    counted as radar, said in parentheses); None when nothing is missing."""
    for used, what, mounted, subscribed, which in (
            (modality.uses_lidar, "LiDAR", rig is None or rig.ego_T_lidar is not None,
             bool(topics.lidar), ""),
            (modality.uses_radar, "radar", rig is None or bool(rig.ego_T_radars),
             bool(topics.radars), radar_topics)):
        if used and not mounted:
            return f"a {modality.label} model needs {what}, but {rig_name} has no {what} " \
                   "mounting"
        if used and not subscribed:
            return f"a {modality.label} model needs {what}, but there is no {what} topic" + \
                (f" ({which})" if which else "")
    return None
