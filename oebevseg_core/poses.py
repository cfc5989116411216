"""Ego poses by timestamp (global_T_ego, i.e. map -> base_link as nuScenes' ego_pose), for
motion compensation outside the devkit: the bag tools and the node fill one from /odom.

``lookup`` answers with the stored matrix when a pose has exactly that stamp (the case of
every nuScenes sensor message, whose ego pose shares its timestamp), interpolates between
the two poses around it otherwise (translation linearly, rotation by slerp), and holds the
nearest end pose for a stamp at most ``max_hold_ns`` outside the stored span. Each answer
says which of these it was.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from oebevseg_core.geometry import make_transform

POSE_KINDS = ("exact", "interpolated", "held", "static")


@dataclass(frozen=True)
class PoseAt:
    global_T_ego: np.ndarray  # (4, 4)
    kind: str  # "exact", "interpolated" or "held"


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (w, x, y, z), shortest arc."""
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: linear, renormalised
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)


class PoseBuffer:
    """At most ``capacity`` poses sorted by stamp (the oldest go first). Thread-safe: the node
    adds from its /odom callback while frames are built elsewhere."""

    def __init__(self, capacity: int = 4000, max_hold_ns: int = 100_000_000) -> None:
        if capacity < 2:
            raise ValueError(f"PoseBuffer capacity must be >= 2, got {capacity}")
        if max_hold_ns < 0:
            raise ValueError(f"PoseBuffer max_hold_ns must be >= 0, got {max_hold_ns}")
        self.capacity, self.max_hold_ns = capacity, max_hold_ns
        self._stamps: list[int] = []
        self._poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (T, t, q)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def span_ns(self) -> tuple[int, int] | None:
        with self._lock:
            return (self._stamps[0], self._stamps[-1]) if self._stamps else None

    def add(self, stamp_ns: int, translation, rotation_wxyz) -> None:
        """Store a pose; a pose with the same stamp replaces the old one. Non-finite values
        or a zero quaternion raise ValueError (nothing is stored)."""
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        q = np.asarray(rotation_wxyz, dtype=np.float64).reshape(4)
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError(f"pose at {stamp_ns} ns is not finite: t={t.tolist()}, "
                             f"q={q.tolist()}")
        entry = (make_transform(t, q), t, q)  # make_transform checks the quaternion's norm
        with self._lock:
            self._insert(int(stamp_ns), entry)

    def add_deferred(self, stamp_ns: int, load) -> None:
        """Store a pose whose (translation, rotation_wxyz) ``load()`` gives when first needed
        (eval-bag reads thousands of /odom messages and uses a few). A pose that then turns
        out bad is dropped as if it had never come."""
        with self._lock:
            self._insert(int(stamp_ns), load)

    def _entry(self, i: int):
        e = self._poses[i]
        if callable(e):
            t, q = e()
            t = np.asarray(t, dtype=np.float64).reshape(3)
            q = np.asarray(q, dtype=np.float64).reshape(4)
            if not (np.isfinite(t).all() and np.isfinite(q).all()):
                raise ValueError("pose is not finite")
            e = self._poses[i] = (make_transform(t, q), t, q)
        return e

    def _insert(self, stamp_ns: int, entry) -> None:
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            self._poses[i] = entry
            return
        self._stamps.insert(i, stamp_ns)
        self._poses.insert(i, entry)
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._poses[0]

    def lookup(self, stamp_ns: int) -> PoseAt | None:
        """The pose at ``stamp_ns``, or None when the buffer cannot give one."""
        with self._lock:
            return self._lookup(int(stamp_ns))

    def _lookup(self, stamp_ns: int) -> PoseAt | None:
        while True:
            try:
                return self._lookup_once(stamp_ns)
            except _BadEntry as bad:  # a deferred pose that did not load: forget it, retry
                del self._stamps[bad.index], self._poses[bad.index]

    def _resolved(self, i: int):
        try:
            return self._entry(i)
        except (ValueError, TypeError, AttributeError) as e:
            raise _BadEntry(i) from e

    def _lookup_once(self, stamp_ns: int) -> PoseAt | None:
        s = self._stamps
        if not s:
            return None
        i = bisect.bisect_left(s, stamp_ns)
        if i < len(s) and s[i] == stamp_ns:
            return PoseAt(self._resolved(i)[0], "exact")
        if 0 < i < len(s):
            (_, t0, q0), (_, t1, q1) = self._resolved(i - 1), self._resolved(i)
            a = (stamp_ns - s[i - 1]) / (s[i] - s[i - 1])
            return PoseAt(make_transform(t0 + a * (t1 - t0), slerp(q0, q1, a)), "interpolated")
        end = 0 if i == 0 else len(s) - 1
        if abs(stamp_ns - s[end]) <= self.max_hold_ns:
            return PoseAt(self._resolved(end)[0], "held")
        return None


class _BadEntry(Exception):
    def __init__(self, index: int) -> None:
        self.index = index
