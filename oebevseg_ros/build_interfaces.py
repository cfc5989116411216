"""The set-up step that builds the ROS interface packages the PyPI wheels lack (``tf2_msgs``,
for /tf and /tf_static; ``vision_msgs``' 3-D detections, for the objects) into this
environment: ``python -m oebevseg_ros.build_interfaces``
(``make venv`` runs it).

Where ``tf2_msgs`` already imports (a ROS install, or an earlier build of the same sources)
nothing is done. The package under ``interfaces/`` is configured with CMake against the
ament_cmake and rosidl generator wheels and installed into ``sys.prefix``: its libraries go
to ``<prefix>/lib``, which the rclpy wheels put on the library path of every process of the
environment, its Python package to the environment's site-packages. Without CMake or a C++
compiler it says so and exits 0: everything but reading transforms works (the node then
takes its calibration from a rig YAML and its ego motion from /odom).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

SOURCES = Path(__file__).resolve().parent.parent / "interfaces"
PACKAGES = ("tf2_msgs", "vision_msgs")
SHARED = ("pypi_wheels.cmake",)  # included by every package's CMakeLists.txt


def _digest(package: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in package.rglob("*") if p.is_file()) + \
        [package.parent / name for name in SHARED]
    for f in files:
        h.update(f.relative_to(package.parent).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def _stamp(prefix: Path, name: str) -> Path:
    return prefix / "share" / name / "oebevseg-sources.sha256"


def _importable(name: str) -> bool:
    """Imports with its C type support, checked in a fresh interpreter (this one may have
    looked for it before it was built)."""
    code = f"from {name}.msg import *  # noqa\nimport {name}.msg as m\n" \
           "from rclpy.type_support import check_for_type_support as c\n" \
           "[c(getattr(m, n)) for n in dir(m) if n[:1].isupper()]"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def _missing_tools() -> str | None:
    if shutil.which("cmake") is None:
        return "no cmake on PATH"
    if not any(shutil.which(c) for c in (os.environ.get("CXX", ""), "c++", "g++", "clang++")
               if c):
        return "no C++ compiler on PATH"
    return None


def build(name: str, prefix: Path, log=print) -> str:
    """Build and install one interface package; returns what was done."""
    source = SOURCES / name
    digest = _digest(source)
    stamp = _stamp(prefix, name)
    ours = stamp.is_file() and stamp.read_text().strip() == digest
    spec = importlib.util.find_spec(name)
    found = Path(spec.origin).parent if spec is not None and spec.origin else None
    if found is not None and not stamp.is_file() and not found.is_relative_to(prefix):
        return f"{name}: provided by {found} (not built)"  # a ROS install's own
    if ours and _importable(name):
        return f"{name}: up to date in {prefix}"
    missing = _missing_tools()
    if missing:
        return (f"{name}: not built ({missing}); the node needs extrinsics_source rig and "
                f"ego_motion_source odom without it")
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), CMAKE_PREFIX_PATH=str(prefix),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    (prefix / "build").mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"{name}-", dir=prefix / "build") as build_dir:
        steps = [
            ["cmake", "-S", str(source), "-B", build_dir, f"-DCMAKE_INSTALL_PREFIX={prefix}",
             f"-DPython3_EXECUTABLE={sys.executable}",
             f"-DPython3_INCLUDE_DIR={sysconfig.get_paths()['include']}",
             "-DBUILD_TESTING=OFF", "-DCMAKE_BUILD_TYPE=Release"],
            ["cmake", "--build", build_dir, "-j", str(os.cpu_count() or 2)],
            ["cmake", "--install", build_dir],
        ]
        log_path = Path(build_dir) / "build.log"
        with log_path.open("w") as out:
            for step in steps:
                if subprocess.run(step, env=env, stdout=out, stderr=subprocess.STDOUT).returncode:
                    tail = log_path.read_text().splitlines()[-25:]
                    raise RuntimeError(f"{name}: `{' '.join(step[:2])}` failed:\n" +
                                       "\n".join(tail))
    if not _importable(name):
        raise RuntimeError(f"{name}: built and installed into {prefix}, but it does not import")
    stamp.write_text(digest + "\n")
    return f"{name}: built into {prefix}"


def main(argv: list[str] | None = None) -> int:
    prefix = Path(sys.prefix)
    try:
        for name in PACKAGES:
            print(f"ROS interfaces: {build(name, prefix)}")
    except KeyboardInterrupt:
        print("ROS interfaces: interrupted; run `make venv` again", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"ROS interfaces: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
