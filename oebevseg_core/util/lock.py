"""One writer per output: an exclusive lock that a command holds on the directory it writes
(a training run, bags, a recording, a world), so a second command aimed at the same output
is refused instead of mixing its files in.

The lock is ``flock`` on a hidden sibling, ``.<name>.lock``, which records the holder's pid
and command. The kernel releases it when its process ends, however it ends, so a lock left
by a killed process is taken over by the next command; the file itself is removed on a
normal release.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path


class OutputInUse(OSError):
    """Another live process holds the output; the message names it."""


class OutputNotWritable(OSError):
    """The output's directory cannot be written (or made); the message names it."""


def lock_path(out: str | Path) -> Path:
    out = Path(os.path.abspath(out))
    return out.parent / f".{out.name}.lock"


@contextlib.contextmanager
def output_lock(out: str | Path, holder: str):
    """Hold ``out`` for the ``with`` block; OutputInUse when another process holds it."""
    path = lock_path(out)
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # the lock is the first thing written: say where, not its name
            raise OutputNotWritable(f"cannot write to {path.parent} ({e.strerror}), where "
                                    f"{Path(out).name} would go") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise OutputInUse(f"{Path(out)} is in use by {who}; wait for it or choose "
                              "another output") from None
        try:  # the holder before may have removed the file between our open and flock
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({holder})\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        os.close(fd)
