"""What the session fixtures make once per test run, shared by the run's workers."""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Callable
from pathlib import Path


def made_once(tmp_path_factory, name: str, make: Callable[[Path], None]) -> Path:
    """``make(path)`` once per test run however many workers it has: the first worker to get
    here makes ``name`` under a lock, in the temporary directory the run's workers share,
    and the others wait and take it (the worlds and bags are the same bytes whoever makes
    them; tests copy what they change). Serially, in the session's own directory."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # pytest-N/, above each worker's popen-gwK/
    out, done = root / "made_once" / name, root / "made_once" / f"{name}.done"
    out.parent.mkdir(exist_ok=True)
    with open(root / "made_once" / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or its worker dies
        if not done.exists():
            shutil.rmtree(out, ignore_errors=True)  # a worker that died making it
            out.mkdir()
            make(out)
            done.touch()
    return out
