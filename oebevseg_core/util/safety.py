"""What ``--force`` may replace: only a directory this project wrote, never the current
directory, one of its parents, the filesystem root or the home directory."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


class RefusedPath(ValueError):
    """An output path that must not be replaced; the message says why."""


def check_output_path(path: str | Path, option: str = "--out") -> Path:
    """The resolved ``path``; refuses '', '.', a parent of the working directory, '/', the home
    directory and an existing non-directory."""
    if str(path).strip() == "":
        raise RefusedPath(f"{option} is empty; name a directory to create")
    p = Path(path).expanduser().resolve()
    cwd = Path.cwd().resolve()
    if p == cwd:
        raise RefusedPath(f"{option} {path!r} is the current directory; name a new "
                          "directory instead")
    if p in cwd.parents:
        raise RefusedPath(f"{option} {path!r} ({p}) contains the current directory")
    if p == Path(p.anchor) or p == Path.home().resolve():
        raise RefusedPath(f"{option} {path!r} is {p}; refusing to write there")
    if p.exists() and not p.is_dir():
        raise RefusedPath(f"{option} {path!r} exists and is not a directory")
    return p


def check_replaceable(path: str | Path, is_ours: Callable[[Path], bool], what: str,
                      force: bool, option: str = "--out") -> Path:
    """``path`` checked by ``check_output_path``; an existing non-empty directory is refused
    unless ``force`` and ``is_ours(path)`` (it holds what this tool writes, ``what``)."""
    p = check_output_path(path, option)
    if p.is_dir() and any(p.iterdir()):
        if not force:
            raise FileExistsError(f"{option} {path} exists and is not empty (pass --force to "
                                  f"replace {what} there)")
        if not is_ours(p):
            raise RefusedPath(f"{option} {path} is not {what}; --force only replaces what "
                              "this tool wrote, so remove it yourself if you mean it")
    return p
