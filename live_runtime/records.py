"""The live loop's records: its configuration, a decided set, a prepared frame, an output,
and what a frame's status says of its quality."""

from __future__ import annotations

from dataclasses import dataclass, field

from live_runtime.frame import FrameReport
from live_runtime.stats import StageTimes
from live_runtime.sync import SyncedSet
from oebevseg_core.instances import InstanceConfig, Vehicle
from oebevseg_core.types import BevPrediction


def frame_quality(report: FrameReport, masked: tuple[str, ...], motion_asked: bool
                  ) -> tuple[list[str], dict[str, str]]:
    """What made a frame less than whole (empty: it was whole) and the values that describe
    it, for its ``frame_status``: the node's and eval-bag's output say both per frame.
    Degraded: static poses where ego motion was asked for (/tf or odometry), masked
    cameras, a LiDAR sweep without points, sweeps lost on the way (the frame is still used
    in each case)."""
    degraded = []
    if motion_asked and report.poses.get("static"):
        degraded.append(f"no ego motion ({report.static_reason or 'static poses'})")
    if masked:
        degraded.append(f"cameras masked: {', '.join(masked)}")
    if report.empty_sweeps:
        degraded.append(f"{report.empty_sweeps} LiDAR sweep(s) without points")
    lost = ", ".join(f"{t} {n}" for t, n in sorted(report.lost_sweeps.items()))
    if lost:
        degraded.append(f"sweeps lost on the way, older ones stacked in their place: {lost}")
    values = {"ego motion": report.motion if motion_asked else "not asked for",
              "masked cameras": ", ".join(masked) or "none",
              "non-finite points dropped": str(report.nonfinite_points),
              "empty LiDAR sweeps": str(report.empty_sweeps),
              "sweeps lost on the way": lost or "none"}
    return degraded, values


@dataclass
class LiveConfig:
    reference: str  # the topic whose messages anchor the sets
    slop_ns: int = 60_000_000
    max_delay_ns: int = 0
    queue_size: int = 10
    offsets_ns: dict[str, int] = field(default_factory=dict)
    stale_timeout_ns: int = 1_000_000_000
    degraded_mode: bool = False
    threshold: float = 0.0  # probabilities below it are published as 0
    bf16: bool = False
    pose_capacity: int = 4000  # ego poses kept (odometry at 50-160 Hz: half a minute or more)
    # A decided set waits for the ego pose at its newest stamp (odometry published just after
    # the image it belongs to, taken by another callback): until a message this much newer
    # than that stamp came, then it goes on with what the pose buffer has.
    pose_wait_ns: int = 200_000_000
    max_cloud_points: int = 2_000_000  # a PointCloud2 with more is dropped unread
    output_timeout_ns: int = 10_000_000_000  # inputs but no output this long: ERROR
    world_frame: str = "map"  # ego motion from /tf: world_frame -> frame_id
    frame_id: str = "base_link"  # the ego frame (parameter frame_id): mountings and outputs
    # How long after a window closes by the clock ``tick`` may decide it. The clock runs ahead
    # of the messages when the executor falls behind (they wait in the DDS reader) or a bag
    # replays slower than real time; without this margin the last set of a burst was decided
    # before its late cameras were taken (seen in the demo: a keyframe lost as "no partner").
    tick_grace_ns: int = 300_000_000
    instances: InstanceConfig = field(default_factory=InstanceConfig)  # vehicles from heads


@dataclass
class LiveOutput:
    prediction: BevPrediction
    stamp_ns: int  # the reference message's stamp
    times: StageTimes  # where its time went
    report: FrameReport
    masked: tuple[str, ...] = ()
    vehicles: list[Vehicle] = field(default_factory=list)  # grouped from the prediction


@dataclass
class DecidedSet:
    """A set the sync decided, with what its frame needs that may change before it is built."""

    synced: SyncedSet
    sweeps: dict[str, list]  # point topic -> the set's message and its earlier sweeps
    infos: dict[str, object]  # camera -> its camera_info when the set was decided
    masked: tuple[str, ...] = ()  # cameras left out (degraded mode)
    lost_sweeps: dict[str, int] = field(default_factory=dict)  # point topic -> lost on the way
    received_ns: int = 0  # when the reference message arrived (the node's clock)
    decided_ns: int = 0  # when the sync decided the set
    static_tf: object = None  # the static TF tree when it was decided (calibration from TF)
    # The ego poses its frame is built with, pinned when the loop hands the set out: a
    # TfBuffer snapshot (ego motion or calibration from TF) or a PoseBuffer (from /odom).
    tf: object = None
    poses: object = None

    @property
    def newest_ns(self) -> int:
        """The newest stamp among the set's messages: the last ego pose its frame needs."""
        return max(self.synced.stamps_ns.values())

    @property
    def stamp_ns(self) -> int:
        return self.synced.stamp_ns


@dataclass
class PreparedFrame:
    """A decided set's frame, decoded and preprocessed for the model."""

    decided: DecidedSet
    stamp_ns: int  # the reference message's stamp: the frame's and its outputs'
    inputs: dict  # prepare_frame's arrays
    report: FrameReport
    started_ns: int = 0  # when its preparation began (the node's clock)
    prepared_ns: int = 0  # when it was ready for the model
