"""Approximate-time synchronisation (message_filters' ApproximateTimeSynchronizer, extended).

As in message_filters: one bounded queue per topic (``queue_size``; the oldest message goes
when a queue overflows), a set is messages of every topic whose stamps lie within ``slop``,
a message with the same stamp as one already queued on its topic replaces it, and
headerless messages are refused unless ``allow_headerless``, in which case their arrival
time is their stamp.

Extended for nuScenes, whose six cameras fire over ~50 ms as the LiDAR sweeps past them:
``offsets_ns`` shifts a topic's stamps before matching (expected trigger delay), sets are
emitted once each and in time order, and everything that leaves without being emitted is
recorded in ``dropped`` with the reason. A set is built around the oldest queued message
(the *anchor*): for each other topic the message closest to the anchor inside the slop
window. The anchor is given up when a topic it still needs has a message newer than
anchor + slop + ``max_delay_ns`` (so ``max_delay_ns`` is how far out of order a topic's
messages may arrive), or when its queue overflows; for the same reason a complete set waits
until a message newer than anchor + slop + ``max_delay_ns`` has been seen (with the default 0,
topics whose messages arrive in order, a set goes out as soon as it is complete).
``flush`` emits what can still be
emitted and drops the rest (end of a bag).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any

from msg_adapters.common import header_stamp_ns
from msg_adapters.errors import MessageError


@dataclass(frozen=True)
class Dropped:
    topic: str
    stamp_ns: int
    reason: str  # "queue overflow" | "duplicate stamp" | "no partner" | "headerless" | "late"


@dataclass
class SyncedSet:
    stamp_ns: int  # the anchor's stamp (offset-corrected)
    messages: dict[str, Any]
    stamps_ns: dict[str, int]  # each message's own header stamp

    @property
    def spread_ns(self) -> int:
        return max(self.stamps_ns.values()) - min(self.stamps_ns.values())


@dataclass
class _Item:
    key: int  # offset-corrected stamp
    stamp: int
    msg: Any


@dataclass
class ApproximateTimeSync:
    topics: list[str]
    queue_size: int = 10
    slop_ns: int = 60_000_000
    offsets_ns: dict[str, int] = field(default_factory=dict)
    allow_headerless: bool = False
    max_delay_ns: int = 0
    dropped: list[Dropped] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.topics:
            raise ValueError("ApproximateTimeSync needs at least one topic")
        if len(set(self.topics)) != len(self.topics):
            raise ValueError(f"topics repeat: {self.topics}")
        if self.queue_size < 1 or self.slop_ns < 0 or self.max_delay_ns < 0:
            raise ValueError("queue_size must be >= 1, slop_ns and max_delay_ns >= 0")
        unknown = set(self.offsets_ns) - set(self.topics)
        if unknown:
            raise ValueError(f"offsets for unknown topics {sorted(unknown)}")
        self._queues: dict[str, list[_Item]] = {t: [] for t in self.topics}
        self._last_emitted: int | None = None
        self._newest: int | None = None  # newest offset-corrected stamp seen on any topic

    def add(self, topic: str, msg: Any, stamp_ns: int | None = None,
            arrival_ns: int | None = None) -> list[SyncedSet]:
        """Queue one message; return the sets it completes (in time order)."""
        if topic not in self._queues:
            raise MessageError(f"topic {topic!r} is not synchronised here ({self.topics})")
        if stamp_ns is None:
            stamp_ns = header_stamp_ns(msg)
        if stamp_ns is None:
            if not self.allow_headerless or arrival_ns is None:
                self.dropped.append(Dropped(topic, -1 if arrival_ns is None else arrival_ns,
                                            "headerless"))
                return []
            stamp_ns = arrival_ns
        key = stamp_ns - self.offsets_ns.get(topic, 0)
        if self._last_emitted is not None and key < self._last_emitted:
            self.dropped.append(Dropped(topic, stamp_ns, "late"))
            return []
        self._newest = key if self._newest is None else max(self._newest, key)
        q = self._queues[topic]
        keys = [it.key for it in q]
        i = bisect.bisect_left(keys, key)
        if i < len(q) and q[i].key == key:
            self.dropped.append(Dropped(topic, q[i].stamp, "duplicate stamp"))
            q[i] = _Item(key, stamp_ns, msg)
        else:
            q.insert(i, _Item(key, stamp_ns, msg))
        while len(q) > self.queue_size:
            old = q.pop(0)
            self.dropped.append(Dropped(topic, old.stamp, "queue overflow"))
        return self._emit()

    def flush(self) -> list[SyncedSet]:
        """Emit whatever is complete, drop the rest (no more messages will come)."""
        out = self._emit(final=True)
        for topic, q in self._queues.items():
            self.dropped.extend(Dropped(topic, it.stamp, "no partner") for it in q)
            q.clear()
        return out

    def pending(self) -> dict[str, int]:
        return {t: len(q) for t, q in self._queues.items()}

    def _emit(self, final: bool = False) -> list[SyncedSet]:
        out = []
        while all(self._queues.values()):
            anchor_topic = min(self._queues, key=lambda t: self._queues[t][0].key)
            anchor = self._queues[anchor_topic][0]
            chosen, hopeless = {anchor_topic: 0}, False
            for topic, q in self._queues.items():
                if topic == anchor_topic:
                    continue
                # Candidates inside [anchor, anchor + slop]; the anchor is the oldest queued.
                best = None
                for j, it in enumerate(q):
                    if it.key - anchor.key > self.slop_ns:
                        break
                    if best is None or abs(it.key - anchor.key) < abs(q[best].key - anchor.key):
                        best = j
                if best is None:
                    if q[-1].key > anchor.key + self.slop_ns + self.max_delay_ns or final:
                        hopeless = True
                    chosen = None
                    break
                chosen[topic] = best
            if chosen is None:
                if not hopeless:
                    break  # wait: a partner may still arrive
                self._queues[anchor_topic].pop(0)
                self.dropped.append(Dropped(anchor_topic, anchor.stamp, "no partner"))
                continue
            items = {t: self._queues[t][j] for t, j in chosen.items()}
            if not final and self.max_delay_ns and \
                    self._newest < anchor.key + self.slop_ns + self.max_delay_ns:
                break  # an earlier set may still arrive out of order: hold this one
            for t, j in chosen.items():
                # Older messages on the topic can never be emitted in time order any more.
                for old in self._queues[t][:j]:
                    self.dropped.append(Dropped(t, old.stamp, "no partner"))
                del self._queues[t][:j + 1]
            self._last_emitted = anchor.key
            out.append(SyncedSet(anchor.key, {t: it.msg for t, it in items.items()},
                                 {t: it.stamp for t, it in items.items()}))
        return out
