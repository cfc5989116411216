"""SIGINT / SIGTERM as one exception that the command line turns into one line and exit
code 128 + signal (130, 143)."""

from __future__ import annotations

import contextlib
import signal


class Interrupted(Exception):
    def __init__(self, signum: int, message: str = "") -> None:
        self.signum = signum
        super().__init__(message or f"stopped by {signal.Signals(signum).name}")


def _raise(signum, frame) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def signals_raise():
    """Inside, SIGINT and SIGTERM raise Interrupted (so ``finally`` blocks clean up)."""
    old = {s: signal.signal(s, _raise) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _exit(signum, frame) -> None:
    raise SystemExit(128 + signum)  # multiprocessing ends a worker on it without a traceback


def worker_signals() -> None:
    """Pool-worker initializer: ignore SIGINT (the parent decides); SIGTERM unwinds the job
    (its ``finally`` blocks run) and ends the worker quietly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit)
