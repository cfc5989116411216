"""Where the package's own files are: the source tree, else the installed share directory."""

from __future__ import annotations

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
