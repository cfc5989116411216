"""Bags made from the synthetic world's for tests: a copy whose /tf_static mounts the sensors
elsewhere (another car's calibration, same recording)."""

from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from bags.typestore import TYPESTORE


def recalibrated_copy(src: Path, dst: Path, shift_m: dict[str, tuple[float, float, float]]
                      ) -> Path:
    """``src`` rewritten to ``dst`` with each named frame's /tf_static translation moved by
    ``shift_m[frame]``; every other message as it was."""
    with AnyReader([src], default_typestore=TYPESTORE) as r, \
            Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TYPESTORE,
                                        offered_qos_profiles=c.ext.offered_qos_profiles)
                 for c in r.connections}
        for c, t, raw in r.messages():
            if c.topic == "/tf_static":
                msg = r.deserialize(raw, c.msgtype)
                for tr in msg.transforms:
                    d = shift_m.get(tr.child_frame_id)
                    if d is not None:
                        v = tr.transform.translation
                        v.x, v.y, v.z = np.add((v.x, v.y, v.z), d).tolist()
                raw = TYPESTORE.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)
    return dst
