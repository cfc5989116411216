"""Topic names: the ones the converter writes and the node and eval-bag consume by default
(docs/architecture.md's topic table), and ``LiveTopics``, the input topics by role."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from oebevseg_core.types import CAMERA_ORDER, RADAR_CHANNELS

GT_TOPIC = "/gt/vehicle_grid"
GT_OBJECTS_TOPIC = "/gt/objects"  # the keyframe's vehicle boxes (vision_msgs/Detection3DArray)
ODOM_TOPIC = "/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
LIDAR_TOPIC = "/LIDAR_TOP"
GRID_OUT = "/bev/vehicle_grid"
HEATMAP_OUT = "/bev/center_heatmap"
# The node's objects under its default name (its parameters are relative to the node: ~/...).
OBJECTS_OUT = "/bev_node/output/objects"
DETECTIONS_OUT = "/bev_node/output/detections"
IMAGE_TOPIC = "/{camera}/image_rect_compressed"
RAW_IMAGE_TOPIC = "/{camera}/image_rect"  # image_transport's raw base topic
INFO_TOPIC = "/{camera}/camera_info"
RADAR_TOPIC = "/{radar}"


def image_topic(cam: str) -> str:
    return IMAGE_TOPIC.format(camera=cam)


def info_topic(cam: str) -> str:
    return INFO_TOPIC.format(camera=cam)


def radar_topic(channel: str) -> str:
    return RADAR_TOPIC.format(radar=channel)


RADAR_TOPICS = tuple(radar_topic(ch) for ch in RADAR_CHANNELS)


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
    def of(cls, camera: str = IMAGE_TOPIC, camera_info: str = INFO_TOPIC,
           lidar: str | None = LIDAR_TOPIC, radar: str = RADAR_TOPIC,
           radar_channels: Iterable[str] = (), odom: str | None = ODOM_TOPIC,
           tf: str | None = None, tf_static: str | None = None) -> LiveTopics:
        """From name patterns (``{camera}``, ``{radar}`` stand for the channel); the defaults
        are the converter's names."""
        return cls(images={c: camera.format(camera=c) for c in CAMERA_ORDER},
                   infos={c: camera_info.format(camera=c) for c in CAMERA_ORDER},
                   lidar=lidar or None, radars={ch: radar.format(radar=ch)
                                                for ch in radar_channels},
                   odom=odom or None, tf=tf or None, tf_static=tf_static or None)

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
