"""What the live-runtime tests share: the converter's input topics, a bag's messages in
order, a set run through the pipeline's entry points, and a child process that echoes
shared-memory frames back."""

from __future__ import annotations

from rosbags.highlevel import AnyReader

from bags.typestore import TYPESTORE
from live_runtime.shared_arrays import BlockReader
from live_runtime.topics import LIDAR_TOPIC, ODOM_TOPIC, LiveTopics, image_topic, info_topic
from oebevseg_core.types import CAMERA_ORDER

TOPICS = LiveTopics(images={c: image_topic(c) for c in CAMERA_ORDER},
                    infos={c: info_topic(c) for c in CAMERA_ORDER}, lidar=LIDAR_TOPIC,
                    odom=ODOM_TOPIC)


def bag_messages(bag):
    """(topic, message) of every non-TF message of ``bag``, in the bag's order."""
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        return [(c.topic, r.deserialize(raw, c.msgtype)) for c, _, raw in r.messages()
                if not c.msgtype.startswith("tf2_msgs/")]


def inputs_of(topics: LiveTopics) -> set[str]:
    """Every topic a node with these ``topics`` subscribes."""
    return {*topics.images.values(), *topics.infos.values(), *topics.radars.values()} | {
        t for t in (topics.lidar, topics.odom, topics.tf, topics.tf_static) if t}


def run_set(pipe, pending):
    """A decided set through the runner's entry points in this thread: ``prepare``,
    ``run_model``, ``record``; its output, or None for a frame that could not be built."""
    built = pipe.prepare(pending)
    if built is None:
        return None
    out = pipe.run_model(built)
    pipe.record(built, out)
    return out


def echo_child(conn):
    """A spawned child: reads each (block name, layout) it is sent and sends copies back,
    until None."""
    reader = BlockReader()
    while (job := conn.recv()) is not None:
        name, layout = job
        conn.send([{k: v.copy() for k, v in item.items()} for item in reader.read(name, layout)])
    reader.close()
