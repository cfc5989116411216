"""The ament_python package: manifest, markers, and a real colcon build."""

import ast
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from msg_adapters.msg_types import T_DETECTION3D_ARRAY, T_DIAGNOSTIC_ARRAY, T_OCCUPANCY_GRID
from tests.domains import ros_domain

ROOT = Path(__file__).resolve().parents[1]


def test_package_xml_is_format_3_ament_python():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "oebevseg_ros"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root.iter("exec_depend")}
    assert {"rclpy", "sensor_msgs", "nav_msgs"} <= deps


# What names a ROS package among the product's imports and message-type strings.
ROS_PACKAGE = re.compile(r"rclpy|ament_index_python|launch|launch_ros|\w+_msgs|\w+_interfaces")
PRODUCT = ("oebevseg_ros", "oebevseg_core", "live_runtime", "msg_adapters", "bags", "launch")


def ros_packages_used() -> set[str]:
    """Every ROS package the installed code imports (at the top or inside a function) or
    names in a message type string ("pkg/msg/Type", which msg_adapters looks up), and
    lifecycle_msgs where rclpy.lifecycle is imported (its services)."""
    used = set()
    for d in PRODUCT:
        for f in (ROOT / d).rglob("*.py"):
            for n in ast.walk(ast.parse(f.read_text(), str(f))):
                names = []
                if isinstance(n, ast.Import):
                    names = [a.name for a in n.names]
                elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
                    names = [n.module]
                elif isinstance(n, ast.Constant) and isinstance(n.value, str):
                    m = re.fullmatch(r"([a-z0-9_]+)/(msg|srv|action)/[A-Z]\w*", n.value)
                    names = [m.group(1)] if m else []
                for name in names:
                    if name.startswith("rclpy.lifecycle"):
                        used.add("lifecycle_msgs")
                    top = name.split(".")[0]
                    if ROS_PACKAGE.fullmatch(top):
                        used.add(top)
    return used


def test_package_xml_declares_every_ros_package_the_code_uses():
    """rosdep installs what package.xml names: every ROS package the node and the tools
    load, lazily or not, is an exec_depend, and none is declared that nothing uses."""
    root = ET.parse(ROOT / "package.xml").getroot()
    declared = {e.text for e in root.iter("exec_depend") if ROS_PACKAGE.fullmatch(e.text)}
    used = ros_packages_used()
    assert {"vision_msgs", "visualization_msgs", "launch_ros", "tf2_msgs"} <= used  # it sees
    assert used - declared == set(), "used but not declared"
    assert declared - used == set(), "declared but not used"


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
    assert (inst / "lib" / "oebevseg_ros" / "bev_managed_node").is_file()
    assert (inst / "share" / "oebevseg_ros" / "config" / "bev_node.param.yaml").is_file()
    assert (inst / "share" / "oebevseg_ros" / "launch" / "bev_node.launch.py").is_file()
    # What the defaults need: the DDS profile and the demo checkpoint, found via the index.
    assert (inst / "share" / "oebevseg_ros" / "config" / "fastdds_large_data.xml").is_file()
    assert (inst / "share" / "oebevseg_ros" / "models" / "demo_cl.pt").is_file()
    # The CPU kernels' sources travel with the package, to be compiled on the target.
    for name in ("scan.cpp", "causal_conv.cpp", "vec.h"):
        assert list(inst.rglob(f"oebevseg_core/ops/kernels/{name}")), name
    _ros2_run_bev_node(tmp_path / "install", bags_dir, tmp_path)


def _ros2_run_bev_node(install: Path, bags_dir: Path, tmp_path: Path) -> None:
    """What `ros2 run oebevseg_ros bev_node` does: source the workspace, find the package
    prefix in the ament index, run lib/<pkg>/bev_node from another directory with the
    installed parameter file (calibration from tf2); fed a bag by the installed replay, it
    publishes grids. Run twice: on the parameter file alone (its checkpoint package://, the
    demo's), then on an imported SimpleBEV camera-only model, whose grids and vehicles must be
    eval-bag's on the same bag."""
    import os

    from bags.eval_bag import evaluate_bags
    from oebevseg_core.engine.checkpoint import read_configs
    from oebevseg_ros.listener import Listener
    from tests.helpers.node import (
        assert_detections_are_eval_bags,
        assert_grids_are_eval_bags,
        environ_set,
    )
    from tests.helpers.simplebev import write_imported_checkpoint

    dump = subprocess.run(["bash", "-c", f"source {install}/setup.bash && env -0"],
                          capture_output=True, text=True, check=True).stdout
    env = dict(kv.split("=", 1) for kv in dump.split("\0") if "=" in kv)
    env["ROS_DOMAIN_ID"] = ros_domain("package")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    prefix = subprocess.run(
        [sys.executable, "-c", "from ament_index_python.packages import get_package_prefix; "
                               "print(get_package_prefix('oebevseg_ros'))"],
        env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(prefix) == install / "oebevseg_ros"
    exe = Path(prefix) / "lib" / "oebevseg_ros" / "bev_node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    params = Path(prefix) / "share" / "oebevseg_ros" / "config" / "bev_node.param.yaml"
    elsewhere = tmp_path / "elsewhere"  # nothing of the source tree around
    elsewhere.mkdir()
    bag = bags_dir / "scene-0001"
    imported = write_imported_checkpoint("simplebev_rgb", tmp_path / "simplebev")
    with environ_set({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}):
        for extra, hardware in (((), "cpu: camera + LiDAR model"),
                                (("-p", f"checkpoint:={imported}"), "cpu: camera-only model")):
            proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params),
                                     *extra], env=env, cwd=elsewhere, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            listener = Listener({"/diagnostics": T_DIAGNOSTIC_ARRAY,
                                 "/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                                 "/bev_node/output/detections":
                                     T_DETECTION3D_ARRAY})
            try:
                diag = listener.wait_for("/diagnostics", timeout=60, proc=proc)[0]
                assert diag.status[0].name == "oebevseg: /bev_node"
                assert diag.status[0].hardware_id.startswith(hardware), diag.status[0]
                # The installed replay feeds it a converted bag; the 1 MB sweeps must arrive.
                replay = subprocess.run(
                    [str(Path(prefix) / "lib" / "oebevseg_ros" / "oebevseg"), "replay",
                     str(bag), "--to-node", "bev_node", "--delay", "0.5",
                     "--rate", "0.25"],
                    env=env, cwd=elsewhere, capture_output=True, text=True, timeout=120)
                assert replay.returncode == 0, replay.stderr
                assert "no Fast DDS profile" not in replay.stderr, replay.stderr
                grids = listener.wait_for("/bev_node/output/vehicle_grid", n=3, timeout=60,
                                          proc=proc)
                if extra:
                    dets = listener.wait_for("/bev_node/output/detections", n=3, timeout=60,
                                             proc=proc)
                    result, _ = evaluate_bags(imported, [bag], tmp_path / "eval_bag",
                                              device="cpu", keep_predictions=True,
                                              progress=False)
                    assert_grids_are_eval_bags(grids, result, read_configs(imported)[0].grid)
                    assert_detections_are_eval_bags(dets, result)
                else:
                    assert len(grids) >= 3
            finally:
                listener.close()
                proc.terminate()
                _, err = proc.communicate(timeout=10)
            assert "no Fast DDS profile" not in err, err
            assert proc.returncode == 0, err


@pytest.mark.skipif(shutil.which("make") is None or not (ROOT / ".venv" / ".installed").exists(),
                    reason="needs make and a venv made by it")
def test_a_second_make_run_installs_nothing():
    """The venv stamp is newer than requirements, constraints and setup files."""
    res = subprocess.run(["make", "-q", ".venv/.installed"], cwd=ROOT, capture_output=True,
                         text=True)
    assert res.returncode == 0, "make would reinstall the venv: " + res.stdout + res.stderr


def test_the_launch_file_declares_the_bring_up_arguments_and_runs_bev_node():
    """The launch package does not install here: the file is read, not run. Its arguments
    and the executable it starts are checked against the package."""
    import ast

    src = (ROOT / "launch" / "bev_node.launch.py").read_text()
    tree = ast.parse(src)
    overrides = next(n for n in ast.walk(tree) if isinstance(n, ast.Assign)
                     and getattr(n.targets[0], "id", "") == "OVERRIDES")
    names = {e.elts[0].value for e in overrides.value.elts}
    declared = {c.args[0].value for c in ast.walk(tree) if isinstance(c, ast.Call)
                and getattr(c.func, "id", "") == "DeclareLaunchArgument" and c.args
                and isinstance(c.args[0], ast.Constant)}
    assert {"checkpoint", "extrinsics_source", "device"} <= names
    assert {"params", "namespace"} <= declared
    from oebevseg_ros.params import BY_NAME

    assert names <= set(BY_NAME)  # each override is a node parameter
    assert {"params", "namespace", "managed"} <= declared
    started = {c.func.id: {k.arg: getattr(k.value, "value", None) for k in c.keywords}
               for c in ast.walk(tree) if isinstance(c, ast.Call)
               and getattr(c.func, "id", "") in ("Node", "LifecycleNode")}
    assert started["Node"]["executable"] == "bev_node"
    assert started["LifecycleNode"]["executable"] == "bev_managed_node"
    package = next(c for c in ast.walk(tree) if isinstance(c, ast.Call)
                   and getattr(c.func, "id", "") == "dict")
    assert {k.arg: getattr(k.value, "value", None) for k in package.keywords}["package"] \
        == "oebevseg_ros"
    setup = (ROOT / "setup.py").read_text()
    assert "bev_node = oebevseg_ros.bev_node:main" in setup
    assert "bev_managed_node = oebevseg_ros.managed_node:main" in setup
