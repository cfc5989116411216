"""The ament_python package: manifest, markers, and a real colcon build."""

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_package_xml_is_format_3_ament_python():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "oebevseg_ros"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root.iter("exec_depend")}
    assert {"rclpy", "sensor_msgs", "nav_msgs"} <= deps


def test_ament_marker_and_script_dir():
    assert (ROOT / "resource" / "oebevseg_ros").is_file()
    cfg = (ROOT / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/oebevseg_ros" in cfg


@pytest.mark.skipif(shutil.which("colcon", path=str(Path(sys.executable).parent)) is None,
                    reason="colcon not installed in this environment")
def test_colcon_build_lays_out_the_ros_install(tmp_path):
    src = tmp_path / "src" / "oebevseg_ros"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "out", "build", "install", "log", "__pycache__", "*.egg-info"))
    colcon = str(Path(sys.executable).parent / "colcon")
    res = subprocess.run([colcon, "--log-base", str(tmp_path / "log"), "build", "--base-paths",
                          str(tmp_path / "src"), "--build-base", str(tmp_path / "build"),
                          "--install-base", str(tmp_path / "install")],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    inst = tmp_path / "install" / "oebevseg_ros"
    assert (inst / "share" / "ament_index" / "resource_index" / "packages" /
            "oebevseg_ros").is_file()
    assert (inst / "share" / "oebevseg_ros" / "package.xml").is_file()
    assert (inst / "lib" / "oebevseg_ros" / "oebevseg").is_file()


@pytest.mark.skipif(shutil.which("make") is None or not (ROOT / ".venv" / ".installed").exists(),
                    reason="needs make and a venv made by it")
def test_a_second_make_run_installs_nothing():
    """The venv stamp is newer than requirements, constraints and setup files."""
    res = subprocess.run(["make", "-q", ".venv/.installed"], cwd=ROOT, capture_output=True,
                         text=True)
    assert res.returncode == 0, "make would reinstall the venv: " + res.stdout + res.stderr
