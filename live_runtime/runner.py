"""The node's work on threads of its own, without ROS: one thread prepares frames (decoding,
preprocessing) while ``infer_threads`` threads run the model on them.

Between the two stages is a one-slot hand-off. A frame is prepared only when it would be
taken as soon as it is ready: the slot is empty and an inference thread is free, or expected
to be free within one preparation (from the stage times of recent frames, the pipeline's
``stats``). Sets decided
meanwhile replace each other (the newest set wins, counted as superseded), so no work goes into
frames nobody runs and a frame does not age in the slot. With more than one
inference thread (each with its own model process) several frames are in flight; outputs
leave in the order their frames were prepared, and one that finishes after a newer frame's
output went out is dropped and counted as superseded too, so that subscribers never see time
run backwards within a pass.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from live_runtime.pipeline import LiveOutput, LivePipeline


class _RateLimited:
    """``warn(text)`` at most once per ``period_s`` (the rest are dropped, not queued)."""

    def __init__(self, warn: Callable[[str], None], period_s: float = 5.0) -> None:
        self.warn, self.period_s, self.last = warn, period_s, -float("inf")

    def __call__(self, text: str) -> None:
        now = time.monotonic()
        if now - self.last >= self.period_s:
            self.last = now
            self.warn(text)


class LiveRunner:
    """``start()`` the threads, ``stop()`` them; ``publish(out)`` is called from an inference
    thread, one output at a time, in the order the frames were prepared."""

    def __init__(self, pipeline: LivePipeline, publish: Callable[[LiveOutput], None],
                 infer_threads: int = 1, warn: Callable[[str], None] = print) -> None:
        if infer_threads < 1:
            raise ValueError(f"infer_threads must be >= 1, got {infer_threads}")
        self.pipeline, self.publish = pipeline, publish
        self._warn_frame, self._warn_output = _RateLimited(warn), _RateLimited(warn)
        self._stopping = threading.Event()
        self._slot = None  # (sequence number, prepared frame) or None
        self._slot_ready = threading.Condition()
        self._gate = threading.Lock()  # held while an output is published
        self._last_out = -1  # sequence number of the newest output published
        # A model call's start, by the pipeline's clock (ns): its stage times say when it is
        # due to end.
        self._busy_since: list[int | None] = [None] * infer_threads
        self._threads = [threading.Thread(target=self._prepare_loop, name="bev_prepare",
                                          daemon=True)]
        self._threads += [threading.Thread(target=self._infer_loop, args=(i,),
                                           name=f"bev_infer_{i}", daemon=True)
                          for i in range(infer_threads)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self, timeout_s: float = 4.0) -> None:
        """Ask every thread to stop and wait for each up to ``timeout_s`` (an inference thread
        finishes the frame it runs first)."""
        self._stopping.set()
        self.pipeline.stop()
        with self._slot_ready:
            self._slot_ready.notify_all()
        for t in self._threads:
            if t.ident is not None:
                t.join(timeout=timeout_s)

    @property
    def alive(self) -> list[str]:
        return [t.name for t in self._threads if t.is_alive()]

    def _wanted(self) -> bool:
        """Whether a frame prepared now would be taken once ready (slot lock held): the slot
        is empty and an inference thread is free or due within one preparation."""
        if self._slot is not None:
            return False
        busy = [t for t in self._busy_since if t is not None]
        stats = self.pipeline.stats
        model_ms = stats.median("inference")
        if len(busy) < len(self._busy_since) or model_ms is None:
            return True
        lead_ns = (model_ms - stats.median("prepare")) * 1e6
        return self.pipeline.clock() >= min(busy) + lead_ns

    def _prepare_loop(self) -> None:
        seq = 0
        while not self._stopping.is_set():
            with self._slot_ready:
                if not self._wanted():
                    self._slot_ready.wait(0.02)  # due times pass without a notification
                    continue
            pending = self.pipeline.next_set(0.2)
            if pending is None:
                continue
            built = self.pipeline.prepare(pending)
            if built is None:
                self._warn_frame(f"skipped a frame: {self.pipeline.stats.recent_errors[-1]}")
                continue
            with self._slot_ready:
                if self._slot is not None:
                    self.pipeline.count_superseded()
                self._slot = (seq, built)
                self._slot_ready.notify()
            seq += 1

    def _run_model(self, index: int, built):
        """The model on ``built`` in inference thread ``index``, which is busy meanwhile."""
        try:
            return self.pipeline.run_model(built)
        finally:
            with self._slot_ready:
                self._busy_since[index] = None
                self._slot_ready.notify_all()

    def _infer_loop(self, index: int) -> None:
        while not self._stopping.is_set():
            with self._slot_ready:
                if self._slot is None:
                    self._slot_ready.wait(0.2)
                job, self._slot = self._slot, None
                if job is not None:
                    self._busy_since[index] = self.pipeline.clock()
                    self._slot_ready.notify_all()  # the slot is free again
            if job is None:
                continue
            seq, built = job
            try:
                out = self._run_model(index, built)
                with self._gate:
                    if seq < self._last_out:
                        self.pipeline.count_superseded()
                        continue
                    self._last_out = seq
                    self.pipeline.record(built, out)
                    if not self._stopping.is_set():
                        self.publish(out)
            except Exception as e:  # noqa: BLE001 - e.g. a stamp no Time can carry
                self.pipeline.count_error("output", f"{type(e).__name__}: {e}")
                self._warn_output(f"could not publish a frame: {e}")
