"""A TF buffer of our own (tf2_ros does not install from wheels): the transform tree of
/tf_static and /tf, and lookups through it at a stamp.

Every frame has at most one parent. A static edge (/tf_static) holds for all time; a
dynamic edge (/tf) keeps a bounded history of stamped transforms in a ``PoseBuffer``, so a
lookup between two of them is interpolated (translation linearly, rotation by slerp) and one
just outside the history is held, exactly as the ego poses from /odom are. A lookup walks
both frames up to their common ancestor and composes the edges on the way.

``lookup(target, source, stamp_ns)`` returns ``target_T_source``: the 4x4 that maps points
in ``source`` coordinates into ``target`` coordinates (tf2's ``lookup_transform(target,
source, time)``). Unknown frames, trees that do not connect, and stamps outside a dynamic
edge's history raise ``TfError`` with a message that names them.

The static edges live in a dict that is replaced, never changed in place, on every update:
``static_edges`` taken at one moment is a snapshot that later /tf_static messages do not
alter (a set decided before a recalibration is built with the calibration it was decided
under). Thread-safe: callbacks add while frames are built in other threads.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from oebevseg_core.geometry import invert_rigid, make_transform
from oebevseg_core.poses import PoseAt, PoseBuffer

# A dynamic edge's stamp this far behind its newest one is a jump back in time (a bag
# replayed again, another bag): that edge starts afresh.
JUMP_BACK_NS = 2_000_000_000
_KIND_ORDER = ("exact", "interpolated", "held")


class TfError(LookupError):
    """A transform the tree cannot give; the message says which and why."""


@dataclass(frozen=True)
class TransformAt:
    matrix: np.ndarray  # (4, 4) target_T_source
    kind: str  # the weakest edge used: "exact" (static edges count as exact), "interpolated"
    # or "held"


StaticEdges = MappingProxyType  # child -> (parent, parent_T_child)


def _weakest(kinds) -> str:
    return max(kinds, key=_KIND_ORDER.index, default="exact")


class TfBuffer:
    """The transform tree: ``set_static`` / ``add`` edges, ``lookup`` chains."""

    def __init__(self, capacity: int = 4000, max_hold_ns: int = 100_000_000) -> None:
        if capacity < 2:
            raise ValueError(f"TfBuffer capacity must be >= 2, got {capacity}")
        self.capacity, self.max_hold_ns = capacity, max_hold_ns
        self._static: StaticEdges = MappingProxyType({})
        self._dynamic: dict[str, tuple[str, PoseBuffer]] = {}
        self._lock = threading.Lock()
        self.jumps = 0  # dynamic edges started afresh because their stamps went back

    # -- edges in --------------------------------------------------------------------------

    def set_static(self, parent: str, child: str, translation, rotation_wxyz) -> None:
        """A time-independent edge ``parent -> child`` (replaces any edge to ``child``)."""
        self._set_statics({child: (parent, _checked(parent, child, translation,
                                                    rotation_wxyz))})

    def _set_statics(self, new: dict[str, tuple[str, np.ndarray]]) -> None:
        """Checked static edges (child -> (parent, T)) in one copy of the table: a message of
        thousands of frames costs one copy, not one per frame."""
        if not new:
            return
        with self._lock:
            edges = dict(self._static)
            edges.update(new)
            self._static = MappingProxyType(edges)
            for child in new:
                self._dynamic.pop(child, None)

    def add(self, stamp_ns: int, parent: str, child: str, translation, rotation_wxyz) -> None:
        """A stamped edge ``parent -> child``. A new parent for ``child`` replaces its edge;
        a stamp more than JUMP_BACK_NS before the edge's newest starts its history afresh
        (counted in ``jumps``). Either way the edge's history is replaced, never emptied in
        place, so a ``snapshot`` taken before keeps the poses of its pass. ValueError
        (nothing stored) for non-finite values or a zero quaternion."""
        _checked(parent, child, translation, rotation_wxyz)
        with self._lock:
            if child in self._static:
                edges = dict(self._static)
                del edges[child]
                self._static = MappingProxyType(edges)
            entry = self._dynamic.get(child)
            jumped = entry is not None and entry[0] == parent and \
                (span := entry[1].span_ns) is not None and stamp_ns < span[1] - JUMP_BACK_NS
            if entry is None or entry[0] != parent or jumped:
                entry = self._dynamic[child] = (parent, PoseBuffer(self.capacity,
                                                                   self.max_hold_ns))
            self.jumps += jumped
            buf = entry[1]
        buf.add(stamp_ns, translation, rotation_wxyz)

    def add_message(self, msg, static: bool) -> list[str]:
        """Every transform of a tf2_msgs/TFMessage (rclpy or rosbags), as tf2 takes them: a
        bad one (non-finite, a zero quaternion, a missing frame) is skipped and the rest are
        stored. Returns what was wrong, one line each: the bad transforms by place and frames,
        and a child given two parents in one message (the later is kept, as tf2 keeps it)."""
        problems, parents, statics = [], {}, {}
        total = len(msg.transforms)
        for i, t in enumerate(msg.transforms, start=1):
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            tr, q = t.transform.translation, t.transform.rotation
            args = (parent, child, (tr.x, tr.y, tr.z), (q.w, q.x, q.y, q.z))
            try:
                if static:  # stored together once the message is read
                    statics[child] = (parent, _checked(*args))
                else:
                    stamp = int(t.header.stamp.sec) * 1_000_000_000 + \
                        int(t.header.stamp.nanosec)
                    self.add(stamp, *args)
            except ValueError as e:
                problems.append(f"bad transform {i} of {total} ({parent or '?'} -> "
                                f"{child or '?'}) skipped: {e}")
                continue
            if static and parents.get(child, parent) != parent:
                problems.append(f"{child} has two parents in one message: {parents[child]} "
                                f"and {parent}; {parent}'s transform is kept")
            parents[child] = parent
        self._set_statics(statics)
        return problems

    def snapshot(self) -> TfBuffer:
        """This tree as it is now, at the cost of one small dict: a later static change, a new
        parent or a jump back in time replaces an edge here rather than changing it, so none
        of them reaches the snapshot. Poses added later to an edge it shares extend that
        edge's history, as they would for a lookup made now."""
        out = TfBuffer(self.capacity, self.max_hold_ns)
        with self._lock:
            out._static, out._dynamic = self._static, dict(self._dynamic)
        return out

    def changes_static(self, msg) -> bool:
        """Whether a /tf_static TFMessage would move or re-parent a frame the static tree
        already has (a recalibration, or another car's bag)."""
        for t in msg.transforms:
            old = self._static.get(t.child_frame_id.lstrip("/"))
            if old is None:
                continue
            tr, q = t.transform.translation, t.transform.rotation
            try:
                new = make_transform((tr.x, tr.y, tr.z), (q.w, q.x, q.y, q.z))
            except ValueError:
                continue  # skipped when it is added
            if old[0] != t.header.frame_id.lstrip("/") or not np.allclose(old[1], new,
                                                                          atol=1e-9):
                return True
        return False

    def clear_dynamic(self) -> None:
        """Forget every /tf edge (a time jump); the static tree and snapshots stay."""
        with self._lock:
            self._dynamic = {}

    # -- what is known ---------------------------------------------------------------------

    @property
    def static_edges(self) -> StaticEdges:
        """The static tree now, as a snapshot later updates do not change."""
        return self._static

    def frames(self) -> set[str]:
        with self._lock:
            edges = {**{c: p for c, (p, _) in self._static.items()},
                     **{c: p for c, (p, _) in self._dynamic.items()}}
        return set(edges) | set(edges.values())

    def span_ns(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps every dynamic edge between the two frames covers (None: no dynamic
        edge on the way, or one with no history)."""
        chain = self._chain(target, source, None)
        spans = [e.span_ns for _, _, e in chain if isinstance(e, PoseBuffer)]
        if not spans or any(s is None for s in spans):
            return None
        return max(s[0] for s in spans), min(s[1] for s in spans)

    # -- lookups ---------------------------------------------------------------------------

    def lookup(self, target: str, source: str, stamp_ns: int,
               static: StaticEdges | None = None) -> TransformAt:
        """``target_T_source`` at ``stamp_ns`` (static edges from ``static`` when given, a
        snapshot from ``static_edges``). Raises TfError."""
        chain = self._chain(target, source, static)
        up_source = np.eye(4)  # ancestor_T_source
        up_target = np.eye(4)  # ancestor_T_target
        kinds = []
        for side, child, edge in chain:
            if isinstance(edge, np.ndarray):
                T = edge
            else:
                at = edge.lookup(stamp_ns)
                if at is None:
                    span = edge.span_ns
                    covers = "no transforms yet" if span is None else \
                        f"transforms cover {span[0]}..{span[1]} ns"
                    raise TfError(f"cannot look up {target} <- {source} at {stamp_ns} ns: "
                                  f"the edge to {child!r} would extrapolate ({covers})")
                T, _ = at.global_T_ego, kinds.append(at.kind)
            if side == "source":
                up_source = T @ up_source
            else:
                up_target = T @ up_target
        return TransformAt(invert_rigid(up_target) @ up_source, _weakest(kinds))

    def _chain(self, target: str, source: str, static: StaticEdges | None):
        """[(side, child, edge)] from each frame up to the common ancestor, nearest first;
        edge is a static (4, 4) or a dynamic PoseBuffer."""
        static = self._static if static is None else static
        with self._lock:
            dynamic = dict(self._dynamic)

        def parent_of(frame):
            if frame in dynamic:
                return dynamic[frame][0], dynamic[frame][1]
            if frame in static:
                return static[frame]
            return None

        known = set(static) | set(dynamic) | {p for p, _ in static.values()} | \
            {p for p, _ in dynamic.values()}
        for frame in (target, source):
            if frame not in known:
                raise TfError(f"frame {frame!r} is not in the TF tree (known: "
                              f"{', '.join(sorted(known)) or 'none'})")

        def up(frame):
            path, seen = [frame], {frame}
            while (edge := parent_of(path[-1])) is not None:
                if edge[0] in seen:
                    raise TfError(f"the TF tree has a loop through {edge[0]!r}")
                path.append(edge[0])
                seen.add(edge[0])
            return path

        src_path, tgt_path = up(source), up(target)
        common = next((f for f in src_path if f in set(tgt_path)), None)
        if common is None:
            raise TfError(f"{target!r} and {source!r} are not connected (their trees have the "
                          f"roots {tgt_path[-1]!r} and {src_path[-1]!r})")
        chain = []
        for side, path in (("source", src_path), ("target", tgt_path)):
            for frame in path[:path.index(common)]:
                chain.append((side, frame, parent_of(frame)[1]))
        return chain


def _checked(parent: str, child: str, translation, rotation_wxyz) -> np.ndarray:
    if not parent or not child:
        raise ValueError(f"a transform needs both frames, got {parent!r} -> {child!r}")
    if parent == child:
        raise ValueError(f"a transform from {parent!r} to itself")
    t = np.asarray(translation, dtype=np.float64).reshape(3)
    q = np.asarray(rotation_wxyz, dtype=np.float64).reshape(4)
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise ValueError(f"transform {parent} -> {child} is not finite: t={t.tolist()}, "
                         f"q={q.tolist()}")
    return make_transform(t, q)


class TfPoses:
    """The ego poses ``world -> base`` from a TfBuffer, answering like a PoseBuffer
    (``lookup(stamp) -> PoseAt | None``, ``span_ns``), so frames are motion-compensated from
    /tf exactly as from /odom."""

    def __init__(self, tf: TfBuffer, world: str, base: str) -> None:
        self.tf, self.world, self.base = tf, world, base

    def lookup(self, stamp_ns: int) -> PoseAt | None:
        try:
            at = self.tf.lookup(self.world, self.base, stamp_ns)
        except TfError:
            return None
        return PoseAt(at.matrix, at.kind)

    @property
    def span_ns(self) -> tuple[int, int] | None:
        try:
            return self.tf.span_ns(self.world, self.base)
        except TfError:
            return None
