"""The model in a process of its own, for callers whose other threads keep Python busy (the node:
its executor, its decoding thread).

Why: PyTorch releases the GIL inside each operator and takes it back after; a small model
runs a few thousand operators per frame, and every other thread that wants the GIL meanwhile
holds it for up to the switch interval, so beside one busy Python thread a forward takes
several times as long. A child process has a GIL of its own.

Prepared frames (``prepare_frame``'s arrays, about 9 MB a frame at 480x224 with LiDAR) go
through a shared-memory block (``shared_arrays``) with only their layout on the pipe; the
predictions (0.6 MB) come back over the pipe. The child ignores SIGINT (its parent decides
when to stop) and ends when the pipe closes, so it never outlives the node.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from live_runtime.shared_arrays import ArrayBlock, BlockReader, NoSharedMemory
from oebevseg_core.types import BevPrediction


class ModelProcessError(RuntimeError):
    """The model process failed to start or died; the message says how."""


def _serve(conn, checkpoint: str, device: str, threads: int, bf16: bool,
           backend: str = "auto") -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import torch

        from oebevseg_core.deploy.backends import load_model
        from oebevseg_core.engine.batch import predict_prepared, required_cameras, warm_up
        from oebevseg_core.engine.device import resolve_device
        from oebevseg_core.util.heap import keep_freed_memory

        keep_freed_memory()  # every frame's tensors come again from the heap (util.heap)
        if threads:
            torch.set_num_threads(threads)
        model, _ = load_model(checkpoint, resolve_device(device), backend, threads, bf16)
        model.eval()
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"could not load {checkpoint}: {type(e).__name__}: {e}"))
        return
    try:
        warm_s = warm_up(model, bf16)  # before "ready": the first real frame runs at speed
    except Exception as e:  # noqa: BLE001 - as above
        conn.send(("error", f"loaded {checkpoint}, but its warm-up forward failed: "
                            f"{type(e).__name__}: {e}"))
        return
    # The model's config goes to the parent, which then needs no copy of the model (and does
    # not read the checkpoint a second time).
    conn.send(("ready", (torch.get_num_threads(), model.cfg.to_dict(), warm_s,
                         required_cameras(model))))
    reader = BlockReader()
    try:
        _serve_frames(conn, model, reader, predict_prepared, bf16)
    finally:
        reader.close()


def _serve_frames(conn, model, reader: BlockReader, predict_prepared, bf16: bool) -> None:
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone or closed the pipe
        if job is None:
            return
        block, layout, stamps = job  # block None: the arrays themselves came in ``layout``
        t0 = time.perf_counter()
        try:
            inputs = layout if block is None else reader.read(block, layout)
            preds = predict_prepared(model, inputs, stamps, bf16=bf16)
            del inputs
        except Exception as e:  # noqa: BLE001 - a frame the model cannot take
            preds, error = None, f"{type(e).__name__}: {e}"
        if preds is None:
            try:
                conn.send(("error", error))
            except (BrokenPipeError, OSError):
                return
            continue
        try:
            conn.send(("ok", [(p.vehicle_prob, p.center, p.offset, p.stamp_ns) for p in preds],
                       time.perf_counter() - t0))
        except (BrokenPipeError, OSError):
            return  # the parent went away while the frame ran


class ModelProcess:
    """``predict(prepared, stamps)`` runs ``predict_prepared`` in a child process.

    If the child dies, or does not answer within the reply timeout (hung, or stopped), the
    call raises ModelProcessError, a hung child is killed, and the next call starts a new one
    (``restarts`` and ``timeouts`` count them); ``revive`` starts a dead one at once. The reply
    timeout is ``reply_timeout_s``, or by default REPLY_FACTOR times the warm-up forward, at
    least MIN_REPLY_S and at most MAX_EXTRA_S more than the warm-up (a warm-up measured on a
    loaded host would otherwise leave a hung model unnoticed for a minute or more)."""

    REPLY_FACTOR = 20.0
    MIN_REPLY_S = 5.0
    MAX_EXTRA_S = 30.0

    def __init__(self, checkpoint: str | Path, device: str = "cpu", threads: int = 0,
                 bf16: bool = False, start_timeout_s: float = 300.0,
                 reply_timeout_s: float | None = None, backend: str = "auto") -> None:
        self.args = (str(checkpoint), device, int(threads), bool(bf16), backend)
        self.start_timeout_s = start_timeout_s
        self._reply_timeout_s = reply_timeout_s
        self.restarts = 0
        self.timeouts = 0
        self.threads = None
        self.model_config = None  # the checkpoint's ModelConfig, from the child
        self.cameras = None  # how many cameras the model takes (None: any), from the child
        self.last_model_s = float("nan")  # the child's own time for the last call
        self.warm_up_s = float("nan")  # its warm-up forward at start-up (engine.batch.warm_up)
        self._proc = self._conn = None
        self._block = ArrayBlock()  # the frames' way in; ours, unlinked by close()
        self.shared_memory = True  # False once no block could be had: the pipe carries them
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that runs DDS threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, *self.args), daemon=True,
                                 name="oebevseg-model")
        self._proc.start()
        child.close()
        if not self._conn.poll(self.start_timeout_s):
            self.close()
            raise ModelProcessError(f"the model process did not start in "
                                    f"{self.start_timeout_s:g} s")
        try:
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            code = self._proc.exitcode
            self.close()
            raise ModelProcessError(f"the model process exited at start-up (code {code})"
                                    ) from None
        if kind != "ready":
            self.close()
            raise ModelProcessError(f"the model process {value}")
        from oebevseg_core.models.config import ModelConfig

        threads, cfg, self.warm_up_s, self.cameras = value
        self.threads, self.model_config = threads, ModelConfig.from_dict(cfg)

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def reply_timeout_s(self) -> float:
        if self._reply_timeout_s:
            return self._reply_timeout_s
        return max(self.MIN_REPLY_S, min(self.REPLY_FACTOR * self.warm_up_s,
                                         self.warm_up_s + self.MAX_EXTRA_S))

    @property
    def dead(self) -> str | None:
        """How the child ended ("pid N, exit code C") if it died since it last answered, else
        None (a closed one starts again with the next frame)."""
        if self._proc is None or self._proc.is_alive():
            return None
        return f"pid {self._proc.pid}, exit code {self._proc.exitcode}"

    def revive(self) -> bool:
        """Start a new child now if this one died; True if it did."""
        if self.dead is None:
            return False
        self.restarts += 1
        self.close()
        self._start()
        return True

    def predict(self, prepared: list[dict[str, np.ndarray]], stamps_ns: list[int]
                ) -> list[BevPrediction]:
        if self._proc is None or not self._proc.is_alive():
            self.restarts += 1
            self.close()
            self._start()
        job = (*self._frame_in(prepared), [int(s) for s in stamps_ns])
        try:
            self._conn.send(job)
            if not self._conn.poll(self.reply_timeout_s):
                self.timeouts += 1
                pid = self.pid
                self._proc.kill()  # hung or stopped: it would never answer
                self.close()
                raise ModelProcessError(f"the model process (pid {pid}) did not answer in "
                                        f"{self.reply_timeout_s:.1f} s: killed; the next frame "
                                        "starts a new one")
            kind, value, *rest = self._conn.recv()
        except (EOFError, OSError) as e:
            self._proc.join(1.0)
            code = self._proc.exitcode
            self.close()
            raise ModelProcessError(f"the model process died (exit code {code}): "
                                    f"{type(e).__name__}; the next frame starts a new one"
                                    ) from None
        if kind != "ok":
            raise ModelProcessError(f"the model process could not run a frame: {value}")
        self.last_model_s = rest[0]
        return [BevPrediction(vehicle_prob=p, center=c, offset=o, stamp_ns=s)
                for p, c, o, s in value]

    def _frame_in(self, prepared: list[dict[str, np.ndarray]]) -> tuple:
        """(block name, layout) of the frame written to shared memory, or (None, the arrays)
        to pickle them down the pipe where no block can be had (said once)."""
        if not self.shared_memory:
            return None, prepared
        try:
            return self._block.write(prepared)
        except NoSharedMemory as e:
            self.shared_memory = False
            warnings.warn(f"model process: {e}; frames go through the pipe instead",
                          RuntimeWarning, stacklevel=2)
            return None, prepared

    def close(self) -> None:
        """Ask the child to stop and wait for it (then kill it)."""
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self._block.close()
        if conn is not None:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
            conn.close()
        if proc is not None:
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)


class ModelPool:
    """``workers`` model processes behind one ``predict`` that any thread may call: each call
    takes a free process (waiting while all are busy). On a small CPU shared with other work,
    two single-threaded processes side by side keep the cores busier than one two-threaded
    process, whose threads wait for each other whenever one is descheduled."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu", threads: int = 0,
                 bf16: bool = False, workers: int = 1,
                 reply_timeout_s: float | None = None, backend: str = "auto") -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        # They start side by side: each imports torch and reads the checkpoint.
        with ThreadPoolExecutor(workers) as ex:
            futures = [ex.submit(ModelProcess, checkpoint, device, threads, bf16,
                                 reply_timeout_s=reply_timeout_s, backend=backend)
                       for _ in range(workers)]
        started = [f.result() for f in futures if f.exception() is None]
        failed = [f.exception() for f in futures if f.exception() is not None]
        if failed:
            for p in started:
                p.close()
            raise failed[0]
        self.processes = started
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        for p in started:
            self._free.put(p)
        first = started[0]
        self.threads, self.model_config = first.threads, first.model_config
        self.cameras = first.cameras

    @property
    def pids(self) -> list[int | None]:
        return [p.pid for p in self.processes]

    @property
    def restarts(self) -> int:
        return sum(p.restarts for p in self.processes)

    @property
    def timeouts(self) -> int:
        return sum(p.timeouts for p in self.processes)

    def dead(self) -> list[str]:
        """The processes that died since they last answered ("pid N, exit code C")."""
        return [d for p in self.processes if (d := p.dead) is not None]

    def revive(self) -> int:
        """Start every dead process again (none may be running a frame: the node calls it
        before it starts inferring); how many were."""
        return sum(p.revive() for p in self.processes)

    def describe(self) -> str:
        n = len(self.processes)
        dead = self.dead()
        return (f"{n} process{'es' if n > 1 else ''} (pid {', '.join(map(str, self.pids))}), "
                f"{self.threads} thread{'s' if self.threads != 1 else ''} each, warm-up "
                f"{max(p.warm_up_s for p in self.processes):.2f} s, reply timeout "
                f"{self.processes[0].reply_timeout_s:.1f} s, restarts {self.restarts}, "
                f"hung and killed {self.timeouts}" +
                (f"; dead: {'; '.join(dead)} (replaced at the next frame)" if dead else ""))

    def predict(self, prepared: list[dict[str, np.ndarray]], stamps_ns: list[int]
                ) -> list[BevPrediction]:
        proc = self._free.get()
        try:
            return proc.predict(prepared, stamps_ns)
        finally:
            self._free.put(proc)

    def close(self) -> None:
        for p in self.processes:
            p.close()


class InThreadModel:
    """The model in the caller's process, run by whichever thread calls ``predict`` (the
    node's ``model_process:=false``); the same interface as ModelPool."""

    processes: tuple = ()

    def __init__(self, checkpoint: str | Path, device: str = "cpu", bf16: bool = False,
                 backend: str = "auto") -> None:
        from live_runtime.loop import in_thread_predictor
        from oebevseg_core.deploy.backends import load_model
        from oebevseg_core.engine.batch import required_cameras, warm_up

        model, _ = load_model(checkpoint, device, backend, bf16=bf16)
        model.eval()
        self.model_config, self.cameras = model.cfg, required_cameras(model)
        self.warm_up_s = warm_up(model, bf16)  # the first frame then runs at speed
        self.predict = in_thread_predictor(model, bf16)

    def describe(self) -> str:
        return f"a thread of the node (no model process), warm-up {self.warm_up_s:.2f} s"

    def dead(self) -> list[str]:
        return []

    def revive(self) -> int:
        return 0

    def close(self) -> None:
        pass
