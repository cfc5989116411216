"""Numpy arrays handed to a child process through shared memory instead of a pipe.

A prepared frame is about 9 MB at 480x224 with LiDAR (six float images and the point grid).
Through a ``multiprocessing`` pipe it is pickled, written in chunks, read and unpickled,
much of it on the sender's CPU. Through shared memory the sender copies it once into a block
the child has mapped, and only the layout (names, shapes, dtypes, offsets) goes over the pipe
(``bench/bench_frame_transport.py`` compares the two).

``ArrayBlock`` is the sender's side: it owns one block, writes a list of array dicts into it
and returns the layout; a frame that needs more room gets a new, larger block (the old one is
unlinked). ``BlockReader`` is the child's side: it maps the block a layout names and returns
numpy views of it, valid until the sender writes the next frame. One frame at a time per
block: the sender must wait for the child's answer before the next ``write``.

The sender unlinks its block on ``close``; if it dies first, multiprocessing's resource
tracker (shared with spawned children) unlinks it when they are all gone.

Where /dev/shm is small (a container's default is 64 MB) a block that does not fit would
kill the writer with SIGBUS on its first touch of a missing page, so ``write`` checks the
free space first and raises ``NoSharedMemory``; the caller then sends the arrays the old way.
"""

from __future__ import annotations

import os
from multiprocessing import shared_memory

import numpy as np

_ALIGN = 64  # every array starts on a cache line


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


Layout = list[dict[str, tuple[int, tuple[int, ...], str]]]  # key -> (offset, shape, dtype)
SHM_DIR = "/dev/shm"


class NoSharedMemory(RuntimeError):
    """No block of the size needed can be made (too little room in /dev/shm, or none)."""


def _free_bytes(path: str = SHM_DIR) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None  # not Linux's tmpfs: let SharedMemory decide
    return st.f_bavail * st.f_frsize


class ArrayBlock:
    """The sender's shared-memory block (created on the first ``write``)."""

    def __init__(self) -> None:
        self._shm: shared_memory.SharedMemory | None = None

    @property
    def name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    def write(self, items: list[dict[str, np.ndarray]]) -> tuple[str, Layout]:
        """Copy ``items`` into the block; returns (block name, layout) for ``BlockReader``."""
        arrays = [{k: np.asarray(v) for k, v in item.items()} for item in items]
        layout: Layout = []
        size = 0
        for item in arrays:
            entry = {}
            for key, a in item.items():
                if a.dtype.hasobject:
                    raise TypeError(f"{key}: object arrays cannot go through shared memory")
                entry[key] = (size, tuple(a.shape), a.dtype.str)
                size += _aligned(a.nbytes)
            layout.append(entry)
        if self._shm is None or self._shm.size < size:
            self.close()
            free = _free_bytes()
            if free is not None and free < 2 * size:  # room for this block and a margin
                raise NoSharedMemory(f"{SHM_DIR} has {free / 2**20:.0f} MiB free, too little "
                                     f"for a {size / 2**20:.0f} MiB block")
            try:
                self._shm = shared_memory.SharedMemory(create=True, size=max(size, _ALIGN))
            except OSError as e:
                raise NoSharedMemory(f"no shared-memory block of {size} bytes: {e}") from e
        buf = self._shm.buf
        for item, entry in zip(arrays, layout):
            for key, a in item.items():
                off, shape, dtype = entry[key]
                np.ndarray(shape, dtype, buffer=buf, offset=off)[...] = a
        return self._shm.name, layout

    def close(self) -> None:
        """Unlink the block (the child's mapping stays valid until it closes it)."""
        shm, self._shm = self._shm, None
        if shm is not None:
            shm.close()
            shm.unlink()


class BlockReader:
    """The child's side: maps the newest block a layout names."""

    def __init__(self) -> None:
        self._shm: shared_memory.SharedMemory | None = None

    def read(self, name: str, layout: Layout) -> list[dict[str, np.ndarray]]:
        """Numpy views of the arrays ``layout`` describes in block ``name`` (no copy)."""
        if self._shm is None or self._shm.name != name:
            self.close()
            self._shm = shared_memory.SharedMemory(name=name)
        buf = self._shm.buf
        return [{k: np.ndarray(shape, dtype, buffer=buf, offset=off)
                 for k, (off, shape, dtype) in entry.items()} for entry in layout]

    def close(self) -> None:
        shm, self._shm = self._shm, None
        if shm is not None:
            try:
                shm.close()
            except BufferError:  # a view is still alive somewhere; the OS frees it at exit
                pass
