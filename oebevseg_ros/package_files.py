"""Where the package's own files are: the source tree, else the installed share directory."""

from __future__ import annotations

import os
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parents[1]
DEMO_CHECKPOINT = SOURCE_ROOT / "models" / "demo_cl.pt"


def package_file(relpath: str) -> Path | None:
    """A file the package ships (``config/...``): from the source tree, else the installed
    package's share directory; None when neither has it."""
    here = SOURCE_ROOT / relpath
    if here.is_file():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        p = Path(get_package_share_directory("oebevseg_ros")) / relpath
        return p if p.is_file() else None
    except Exception:  # noqa: BLE001 - no ament index (pip-only install)
        return None


PACKAGE_URL = "package://"


def resolve_package_url(value: str) -> str:
    """``package://<package>/<path>`` -> that file of the package's share directory (the
    source tree for this package when run from it), as ROS resource URLs name them; any other
    value unchanged. FileNotFoundError names what is missing."""
    if not value.startswith(PACKAGE_URL):
        return value
    package, _, rel = value[len(PACKAGE_URL):].partition("/")
    if not package or not rel:
        raise FileNotFoundError(f"{value!r} is not package://<package>/<path>")
    inside = os.path.normpath(rel)
    if os.path.isabs(rel) or inside == ".." or inside.startswith(".." + os.sep):
        # Lexically, not by resolving links: a symlink-install's share files are links into
        # the source tree, and they are the package's own.
        raise FileNotFoundError(f"{value}: the path leaves package {package}'s directory; "
                                "package:// names a file inside it")
    rel = inside
    if package == "oebevseg_ros":
        found = package_file(rel)
        if found is None:
            raise FileNotFoundError(f"{value}: oebevseg_ros has no {rel} (neither in the source "
                                    "tree nor in an installed share directory)")
        return str(found)
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )
    except ImportError:
        raise FileNotFoundError(f"{value}: no ament index here to find {package}") from None
    try:
        path = Path(get_package_share_directory(package)) / rel
    except PackageNotFoundError:
        raise FileNotFoundError(f"{value}: package {package} is not installed (AMENT_PREFIX_PATH"
                                " does not list it)") from None
    if not path.is_file():
        raise FileNotFoundError(f"{value}: {path} does not exist")
    return str(path)
