"""Files that are never half written under their real name: a temporary sibling, fsync,
atomic rename (checkpoints, JSON results, pictures)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

_UMASK = os.umask(0)  # read once (setting it is process-wide, so never in a writer's path)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_output(path: str | Path):
    """Yield a binary file object; on success it replaces ``path`` whole, on any error (or
    Ctrl-C) the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".partial",
                               dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # what open() would give, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def remove_stale_partials(directory: str | Path) -> list[Path]:
    """Remove the ``.<name>.<pid>.<random>.partial`` files ``atomic_output`` left in
    ``directory`` when its process was killed mid-write (that pid no longer running)."""
    removed = []
    for p in Path(directory).glob(".*.partial"):
        parts = p.name.rsplit(".", 3)
        if len(parts) == 4 and parts[1].isdigit() and p.is_file() and \
                not process_alive(int(parts[1])):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_output(path) as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """An RGB uint8 picture as PNG (the name must end in .png)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"picture name {path} must end in .png")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode {path} as PNG")
    return write_bytes_atomic(path, buf.tobytes())
