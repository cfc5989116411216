"""An output bag that exists under its name only once complete (eval-bag, record, the demo).

Written at ``<parent>/.partial-<name>-<pid>/<name>`` and, on ``commit``, given chunk CRCs and
renamed; ``abandon`` (an error, a signal) removes it. A SIGKILLed run's staging directory is
removed by the next run writing into the same parent.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

from bags.convert import WRITER_KEY, check_bag_target, finish_bag, remove_stale_partials
from bags.typestore import TYPESTORE
from oebevseg_core.util.safety import check_output_path


class StagedBag:
    """A rosbag2 MCAP writer whose connections are made on first use."""

    def __init__(self, out: str | Path, force: bool = False, writer: str = "record") -> None:
        """``writer``: the command writing it, marked in its metadata; ``force`` replaces only
        a bag that command wrote."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.final = check_output_path(out)
        check_bag_target(self.final, force, writer)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.final.parent)
        self.staging = self.final.parent / f".partial-{self.final.name}-{os.getpid()}"
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir(mode=0o700)  # sensor data: the owner's only until it is whole
        self.writer = Writer(self.staging / self.final.name, version=9,
                             storage_plugin=StoragePlugin.MCAP)
        self.writer.set_custom_data(WRITER_KEY, writer)
        self.writer.open()
        self.conns: dict[str, object] = {}
        self.count = 0
        self.closed = False

    def write_raw(self, topic: str, msgtype: str, log_time_ns: int, raw: bytes) -> None:
        """Serialised CDR bytes as they came (from a bag or a raw subscription)."""
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        self.writer.write(self.conns[topic], int(log_time_ns), bytes(raw))
        self.count += 1

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg) -> None:
        """A rosbags message object, serialised with the Jazzy type store."""
        self.write_raw(topic, msgtype, log_time_ns, TYPESTORE.serialize_cdr(msg, msgtype))

    def commit(self) -> Path:
        self.writer.close()
        self.closed = True
        finish_bag(self.staging / self.final.name, self.final)
        shutil.rmtree(self.staging, ignore_errors=True)
        return self.final

    def abandon(self) -> None:
        if not self.closed:
            with contextlib.suppress(Exception):
                self.writer.close()
            self.closed = True
        shutil.rmtree(self.staging, ignore_errors=True)
