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
def test_colcon_build_lays_out_the_ros_install_and_ros2_run_works(tmp_path, bags_dir):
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
    assert (inst / "share" / "oebevseg_ros" / "config" / "bev_node.param.yaml").is_file()
    assert (inst / "share" / "oebevseg_ros" / "launch" / "bev_node.launch.py").is_file()
    # The CPU kernels' sources travel with the package, to be compiled on the target.
    for name in ("scan.cpp", "causal_conv.cpp", "vec.h"):
        assert list(inst.rglob(f"oebevseg_core/ops/kernels/{name}")), name
    _ros2_run_bev_node(tmp_path / "install", bags_dir, tmp_path)


def _ros2_run_bev_node(install: Path, bags_dir: Path, tmp_path: Path) -> None:
    """What `ros2 run oebevseg_ros bev_node` does: source the workspace, find the package
    prefix in the ament index, run lib/<pkg>/bev_node; it must publish."""
    import os

    from oebevseg_ros.listener import Listener

    dump = subprocess.run(["bash", "-c", f"source {install}/setup.bash && env -0"],
                          capture_output=True, text=True, check=True).stdout
    env = dict(kv.split("=", 1) for kv in dump.split("\0") if "=" in kv)
    env["ROS_DOMAIN_ID"] = str(170 + os.getpid() % 60)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    prefix = subprocess.run(
        [sys.executable, "-c", "from ament_index_python.packages import get_package_prefix; "
                               "print(get_package_prefix('oebevseg_ros'))"],
        env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(prefix) == install / "oebevseg_ros"
    exe = Path(prefix) / "lib" / "oebevseg_ros" / "bev_node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    rig = bags_dir / "scene-0001.rig.yaml"
    params = Path(prefix) / "share" / "oebevseg_ros" / "config" / "bev_node.param.yaml"
    proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params), "-p",
                             f"checkpoint:={ROOT / 'models' / 'demo_cl.pt'}", "-p",
                             f"rig_calibration:={rig}"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update({k: env[k] for k in saved})
    listener = Listener({"/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"})
    try:
        diag = listener.wait_for("/diagnostics", timeout=60, proc=proc)[0]
        assert diag.status[0].name == "oebevseg: bev_node"
    finally:
        listener.close()
        proc.terminate()
        proc.communicate(timeout=10)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    assert proc.returncode == 0


@pytest.mark.skipif(shutil.which("make") is None or not (ROOT / ".venv" / ".installed").exists(),
                    reason="needs make and a venv made by it")
def test_a_second_make_run_installs_nothing():
    """The venv stamp is newer than requirements, constraints and setup files."""
    res = subprocess.run(["make", "-q", ".venv/.installed"], cwd=ROOT, capture_output=True,
                         text=True)
    assert res.returncode == 0, "make would reinstall the venv: " + res.stdout + res.stderr
