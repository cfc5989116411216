"""Approximate-time synchronisation (message_filters' ApproximateTimeSynchronizer, extended).

As in message_filters: one bounded queue per topic (``queue_size``; the oldest message goes
when a queue overflows), a set is messages of every topic whose stamps lie within ``slop``,
a message with the same stamp as one already queued on its topic replaces it, and
headerless messages are refused unless ``allow_headerless``, in which case their arrival
time is their stamp.

Extended for nuScenes, whose six cameras fire over ~50 ms as the LiDAR sweeps past them:
``offsets_ns`` shifts a topic's stamps before matching (expected trigger delay), sets are
emitted once each and in time order, and everything that leaves without being emitted is
counted per topic and reason (``drop_counts``), the most recent ``recent_drops`` of them kept
in ``dropped``. A set is built around the oldest queued message (the *anchor*): for each other
topic the message closest to the anchor inside the slop window. The anchor is given up when a
topic it still needs has a message newer than anchor + slop + ``max_delay_ns`` (so
``max_delay_ns`` is how far out of order a topic's messages may arrive), or when its queue
overflows; for the same reason a complete set waits until a message newer than
anchor + slop + ``max_delay_ns`` has been seen (with the default 0, topics whose messages
arrive in order, a set goes out as soon as it is complete). A stamp at or before the last
emitted set's is late (so a set goes out at most once per stamp), unless it is more than
``jump_back_ns`` (beyond the slop and ``max_delay_ns``) behind the newest stamp seen: that is
a time jump (a bag loop, a simulator
reset, the next bag): the sets complete by then are decided as at the end of a bag, then the
queues are cleared and matching starts afresh (counted in ``jumps``).
``flush`` emits what can still be emitted and drops the rest (end of a bag).

With a ``reference`` topic (LIDAR_TOP, or CAM_FRONT for camera-only) every set is built around
one of its messages instead: for each other topic the message nearest the reference stamp
within +-``slop``, decided once no nearer one can still come: a message at or after the
reference stamp has arrived on that topic, or any topic has passed the reference by as much
as the nearest candidate lies before it (or passed the whole window), by ``max_delay_ns``
more. Messages of the
other topics are not consumed by a set, so consecutive references may share a partner (a 12 Hz
camera between 20 Hz LiDAR sweeps), and which partners a reference gets does not depend on
which other references were fed: a bag scored keyframe by keyframe and the same bag replayed
live give the same sets for the keyframes.

Messages arriving in time order cost O(1) amortised per ``add`` whatever the queue size.
"""

from __future__ import annotations

import bisect
import numbers
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from msg_adapters.common import header_stamp_ns
from msg_adapters.errors import MessageError

DROP_REASONS = ("queue overflow", "duplicate stamp", "no partner", "headerless", "late",
                "time jump")


@dataclass(frozen=True)
class Dropped:
    topic: str
    stamp_ns: int
    reason: str  # one of DROP_REASONS


@dataclass
class SyncedSet:
    stamp_ns: int  # the anchor's stamp (offset-corrected)
    messages: dict[str, Any]
    stamps_ns: dict[str, int]  # each message's own header stamp

    @property
    def spread_ns(self) -> int:
        return max(self.stamps_ns.values()) - min(self.stamps_ns.values())


class _Queue:
    """Messages of one topic sorted by key; the front leaves by moving a head index, so
    in-order traffic appends and pops in O(1) amortised."""

    def __init__(self) -> None:
        self.keys: list[int] = []
        self.items: list[tuple[int, Any]] = []  # (own stamp, message)
        self.head = 0

    def __len__(self) -> int:
        return len(self.keys) - self.head

    def key(self, i: int) -> int:
        return self.keys[self.head + i]

    def item(self, i: int) -> tuple[int, Any]:
        return self.items[self.head + i]

    def insert(self, key: int, stamp: int, msg: Any) -> tuple[int, Any] | None:
        """Insert in key order; a message with the same key replaces (and returns) the old."""
        if len(self) == 0 or key > self.keys[-1]:
            self.keys.append(key)
            self.items.append((stamp, msg))
            return None
        i = bisect.bisect_left(self.keys, key, lo=self.head)
        if i < len(self.keys) and self.keys[i] == key:
            old, self.items[i] = self.items[i], (stamp, msg)
            return old
        self.keys.insert(i, key)
        self.items.insert(i, (stamp, msg))
        return None

    def pop_front(self, n: int = 1) -> list[tuple[int, Any]]:
        out = self.items[self.head:self.head + n]
        # The slots stay until the next compaction; the messages must not (a queue would
        # otherwise keep up to 64 popped LiDAR sweeps, or one huge cloud, alive).
        self.items[self.head:self.head + n] = [None] * len(out)
        self.head += n
        if self.head > 64 and self.head * 2 > len(self.keys):  # compact now and then
            del self.keys[:self.head], self.items[:self.head]
            self.head = 0
        return out

    def clear(self) -> list[tuple[int, Any]]:
        return self.pop_front(len(self))


def _check_int(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"ApproximateTimeSync.{name} must be an integer >= {minimum}, "
                         f"got {value!r}")


@dataclass
class ApproximateTimeSync:
    topics: list[str]
    queue_size: int = 10
    slop_ns: int = 60_000_000
    offsets_ns: dict[str, int] = field(default_factory=dict)
    allow_headerless: bool = False
    max_delay_ns: int = 0
    jump_back_ns: int = 1_000_000_000
    recent_drops: int = 1000
    reference: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.topics, (str, bytes)) or not all(
                isinstance(t, str) and t for t in self.topics):
            raise ValueError(f"ApproximateTimeSync.topics must be a list of topic names, got "
                             f"{self.topics!r}")
        self.topics = list(self.topics)
        if not self.topics:
            raise ValueError("ApproximateTimeSync needs at least one topic")
        if len(set(self.topics)) != len(self.topics):
            raise ValueError(f"topics repeat: {self.topics}")
        _check_int("queue_size", self.queue_size, 1)
        for name in ("slop_ns", "max_delay_ns", "jump_back_ns", "recent_drops"):
            _check_int(name, getattr(self, name), 0)
        if self.reference is not None and self.reference not in self.topics:
            raise ValueError(f"reference topic {self.reference!r} is not one of {self.topics}")
        unknown = set(self.offsets_ns) - set(self.topics)
        if unknown:
            raise ValueError(f"offsets for unknown topics {sorted(unknown)}")
        for t, v in self.offsets_ns.items():
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"offset of {t!r} must be integer nanoseconds, got {v!r}")
        self._queues: dict[str, _Queue] = {t: _Queue() for t in self.topics}
        self._last_emitted: int | None = None
        self._newest: int | None = None  # newest offset-corrected stamp seen on any topic
        self._recent: deque[Dropped] = deque(maxlen=self.recent_drops)
        self._used: dict[str, set[int]] = {t: set() for t in self.topics}  # partners, by key
        self.drop_counts: Counter[tuple[str, str]] = Counter()  # (topic, reason) -> count
        self.jumps = 0

    @property
    def newest_ns(self) -> int | None:
        """The newest (offset-corrected) stamp seen on any topic, or None before the first."""
        return self._newest

    @property
    def dropped(self) -> list[Dropped]:
        """The most recent drops (at most ``recent_drops``), oldest first."""
        return list(self._recent)

    def _drop(self, topic: str, stamp_ns: int, reason: str) -> None:
        self.drop_counts[(topic, reason)] += 1
        self._recent.append(Dropped(topic, stamp_ns, reason))

    def add(self, topic: str, msg: Any, stamp_ns: int | None = None,
            arrival_ns: int | None = None) -> list[SyncedSet]:
        """Queue one message; return the sets it completes (in time order)."""
        if topic not in self._queues:
            raise MessageError(f"topic {topic!r} is not synchronised here ({self.topics})")
        if stamp_ns is None:
            stamp_ns = header_stamp_ns(msg)
        if stamp_ns is None:
            if not self.allow_headerless or arrival_ns is None:
                self._drop(topic, -1 if arrival_ns is None else int(arrival_ns), "headerless")
                return []
            stamp_ns = arrival_ns
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, numbers.Integral):
            raise MessageError(f"stamp of a {topic!r} message must be integer nanoseconds, "
                               f"got {stamp_ns!r}")
        stamp_ns = int(stamp_ns)
        key = stamp_ns - self.offsets_ns.get(topic, 0)
        before: list[SyncedSet] = []
        if self._newest is not None and \
                key < self._newest - self.jump_back_ns - self.max_delay_ns - self.slop_ns:
            before = self._emit(final=True)  # nothing more comes for them: decide them now
            self._reset()
        if self._is_late(topic, key):
            self._drop(topic, stamp_ns, "late")
            return before
        self._newest = key if self._newest is None else max(self._newest, key)
        q = self._queues[topic]
        replaced = q.insert(key, stamp_ns, msg)
        if replaced is not None:
            self._drop(topic, replaced[0], "duplicate stamp")
        if len(q) > self.queue_size:
            used = self._used[topic]
            for stamp, _ in q.pop_front(len(q) - self.queue_size):
                key = stamp - self.offsets_ns.get(topic, 0)
                if key in used:
                    used.discard(key)
                else:
                    self._drop(topic, stamp, "queue overflow")
        return before + self._emit()

    def _is_late(self, topic: str, key: int) -> bool:
        if self._last_emitted is None:
            return False
        if self.reference is None or topic == self.reference:
            return key <= self._last_emitted
        return key < self._last_emitted - self.slop_ns  # no later reference can use it

    def _discard(self, topic: str, taken: list[tuple[int, Any]]) -> None:
        """Messages leaving a queue: those never part of a set count as "no partner"."""
        used = self._used[topic]
        for stamp, _ in taken:
            key = stamp - self.offsets_ns.get(topic, 0)
            if key in used:
                used.discard(key)
            else:
                self._drop(topic, stamp, "no partner")

    def _reset(self) -> None:
        """Time jumped backwards: what is queued can never match what comes next."""
        for topic, q in self._queues.items():
            for stamp, _ in q.clear():
                self._drop(topic, stamp, "time jump")
        self._last_emitted = self._newest = None
        for used in self._used.values():
            used.clear()
        self.jumps += 1

    def flush(self) -> list[SyncedSet]:
        """Emit whatever is complete, drop the rest (no more messages will come)."""
        out = self._emit(final=True)
        for topic, q in self._queues.items():
            self._discard(topic, q.clear())
        return out

    def advance_to(self, stamp_ns: int) -> list[SyncedSet]:
        """Declare that the clock stamping the messages has reached ``stamp_ns`` (a live
        node's estimate when no message has come for a while): windows that closed before it
        are decided, so the last set of a burst does not wait for the next burst."""
        if self._newest is None or stamp_ns <= self._newest:
            return []
        self._newest = int(stamp_ns)
        return self._emit()

    def pending(self) -> dict[str, int]:
        return {t: len(q) for t, q in self._queues.items()}

    def _nearest(self, q: _Queue, anchor: int) -> int | None:
        """Index of the message nearest the anchor within [anchor, anchor + slop]."""
        best = None
        for j in range(len(q)):
            k = q.key(j)
            if k - anchor > self.slop_ns:
                break
            if best is None or abs(k - anchor) < abs(q.key(best) - anchor):
                best = j
        return best

    def _emit(self, final: bool = False) -> list[SyncedSet]:
        if self.reference is not None:
            return self._emit_referenced(final)
        out = []
        while all(len(q) for q in self._queues.values()):
            anchor_topic = min(self._queues, key=lambda t: self._queues[t].key(0))
            anchor = self._queues[anchor_topic].key(0)
            chosen, hopeless = {anchor_topic: 0}, False
            for topic, q in self._queues.items():
                if topic == anchor_topic:
                    continue
                best = self._nearest(q, anchor)
                if best is None:
                    if q.key(len(q) - 1) > anchor + self.slop_ns + self.max_delay_ns or final:
                        hopeless = True
                    chosen = None
                    break
                chosen[topic] = best
            if chosen is None:
                if not hopeless:
                    break  # wait: a partner may still arrive
                stamp, _ = self._queues[anchor_topic].pop_front()[0]
                self._drop(anchor_topic, stamp, "no partner")
                continue
            if not final and self.max_delay_ns and \
                    self._newest < anchor + self.slop_ns + self.max_delay_ns:
                break  # an earlier set may still arrive out of order: hold this one
            messages, stamps = {}, {}
            for t, j in chosen.items():
                taken = self._queues[t].pop_front(j + 1)
                # Older messages on the topic can never be emitted in time order any more.
                for stamp, _ in taken[:-1]:
                    self._drop(t, stamp, "no partner")
                stamps[t], messages[t] = taken[-1]
            self._last_emitted = anchor
            out.append(SyncedSet(anchor, messages, stamps))
        return out


    def _partner(self, q: _Queue, anchor: int, final: bool) -> tuple[bool, int | None]:
        """(decided, index of the nearest message within +-slop of ``anchor`` or None)."""
        best = None
        for j in range(len(q)):
            k = q.key(j)
            if k > anchor + self.slop_ns:
                break
            if best is None or abs(k - anchor) < abs(q.key(best) - anchor):
                best = j
        if final or self._newest > anchor + self.slop_ns + self.max_delay_ns:
            return True, best  # the window has closed on every topic
        if best is not None and \
                self._newest > 2 * anchor - q.key(best) + self.max_delay_ns:
            # The streams have passed as far beyond the anchor as ``best`` lies before it: a
            # nearer message would have had to arrive by now (``max_delay_ns`` out of order).
            return True, best
        # Arriving in order, a topic's later messages lie farther from the anchor than one
        # at or after it.
        return self.max_delay_ns == 0 and len(q) > 0 and q.key(len(q) - 1) >= anchor, best

    def _emit_referenced(self, final: bool) -> list[SyncedSet]:
        out, ref_q = [], self._queues[self.reference]
        while len(ref_q):
            anchor = ref_q.key(0)
            chosen, decided = {}, True
            for topic, q in self._queues.items():
                if topic == self.reference:
                    continue
                old = 0
                while old < len(q) and q.key(old) < anchor - self.slop_ns:
                    old += 1
                if old:  # too old for this reference, hence for every later one
                    self._discard(topic, q.pop_front(old))
                done, best = self._partner(q, anchor, final)
                decided &= done
                chosen[topic] = best
            if not decided:
                break
            stamp, msg = ref_q.pop_front()[0]
            if any(j is None for j in chosen.values()):
                self._drop(self.reference, stamp, "no partner")
                continue
            messages, stamps = {self.reference: msg}, {self.reference: stamp}
            for t, j in chosen.items():
                stamps[t], messages[t] = self._queues[t].item(j)
                self._used[t].add(self._queues[t].key(j))
            self._last_emitted = anchor
            out.append(SyncedSet(anchor, messages, stamps))
        return out
