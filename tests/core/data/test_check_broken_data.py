"""Broken data never passes as fine: check-dataset, the loader and convert name the file."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oebevseg_core.data.check import check_dataset
from oebevseg_core.data.nuscenes_dataset import DatasetError, NuScenesBevDataset

CLI = [sys.executable, "-m", "oebevseg_ros.cli"]


def first(root: Path, modality: str) -> Path:
    prefix = {"camera": "samples/CAM_FRONT/", "lidar": "samples/LIDAR_TOP/"}[modality]
    sds = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    return root / next(s["filename"] for s in sds if s["filename"].startswith(prefix))


def edit_table(root: Path, table: str, fn) -> None:
    path = root / "v1.0-mini" / f"{table}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


def truncate_jpeg(root):
    p = first(root, "camera")
    p.write_bytes(p.read_bytes()[:1000])
    return p.name, "truncated JPEG"


def empty_lidar(root):
    p = first(root, "lidar")
    p.write_bytes(b"")
    return p.name, "empty LiDAR file"


def nan_lidar(root):
    p = first(root, "lidar")
    raw = np.fromfile(p, dtype="<f4")
    raw[7] = np.nan
    raw.tofile(p)
    return p.name, "non-finite"


def pose_without_translation(root):
    edit_table(root, "ego_pose", lambda rows: rows[3].pop("translation"))
    return "ego_pose", "translation"


def zero_quaternion(root):
    edit_table(root, "ego_pose", lambda rows: rows[2].__setitem__("rotation", [0, 0, 0, 0]))
    return "ego_pose", "not a unit quaternion"


def nan_translation(root):
    def bad(rows):
        rows[1]["translation"] = [float("nan"), 0.0, 0.0]
    path = root / "v1.0-mini" / "ego_pose.json"
    rows = json.loads(path.read_text())
    bad(rows)
    path.write_text(json.dumps(rows))  # json writes NaN, as a careless tool would
    return "ego_pose", "non-finite"


def no_splits_file(root):
    (root / "v1.0-mini" / "scene_splits.json").unlink()
    return "split train", "0 keyframes"


CASES = [truncate_jpeg, empty_lidar, nan_lidar, pose_without_translation, zero_quaternion,
         nan_translation, no_splits_file]


@pytest.mark.parametrize("corrupt", CASES, ids=[c.__name__ for c in CASES])
def test_check_dataset_fails_on_broken_data(synth_root, tmp_path, corrupt):
    root = tmp_path / "nuscenes"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("synth_debug"))
    where, what = corrupt(root)
    try:
        report = check_dataset(root, "v1.0-mini")
    except DatasetError as e:  # the devkit itself could not load the tables
        out = str(e)
    else:
        assert not report.ok
        out = report.summary()
    assert where in out and what in out, out
    assert "OK:" not in out, out


def test_check_dataset_command_exits_non_zero_with_the_problem(synth_root, tmp_path):
    root = tmp_path / "nuscenes"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("synth_debug"))
    name, what = truncate_jpeg(root)
    res = subprocess.run(CLI + ["check-dataset", "--dataroot", str(root)], capture_output=True,
                         text=True)
    assert res.returncode == 1 and name in res.stdout and what in res.stdout, res.stdout
    assert "Traceback" not in res.stderr


def test_the_loader_refuses_a_truncated_jpeg(synth_root, tmp_path):
    root = tmp_path / "nuscenes"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("synth_debug"))
    name, _ = truncate_jpeg(root)
    ds = NuScenesBevDataset(root, "v1.0-mini", None)
    sds = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    sample = next(s["sample_token"] for s in sds if s["filename"].endswith(name))
    with pytest.raises(DatasetError, match=re.escape(name) + ".*truncated JPEG"):
        ds.frame_and_boxes(sample)
    assert check_dataset(synth_root, "v1.0-mini").ok  # the untouched world still passes


def test_convert_refuses_a_truncated_jpeg(synth_root, tmp_path):
    root = tmp_path / "nuscenes"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("synth_debug"))
    name, _ = truncate_jpeg(root)
    res = subprocess.run(CLI + ["convert", "--dataroot", str(root), "--out",
                                str(tmp_path / "bags"), "--workers", "1", "--quiet"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and name in res.stderr and "truncated JPEG" in res.stderr, \
        res.stderr
    assert "Traceback" not in res.stderr
    left = [p.name for p in (tmp_path / "bags").iterdir()] if (tmp_path / "bags").exists() else []
    assert not any(n.startswith(".partial") for n in left), left


@pytest.mark.parametrize("corrupt", ["empty sample_data", "pose without translation"])
def test_convert_on_inconsistent_tables_is_one_line_and_leaves_nothing(synth_root, tmp_path,
                                                                       corrupt):
    root = tmp_path / "nuscenes"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("synth_debug"))
    if corrupt == "empty sample_data":
        (root / "v1.0-mini" / "sample_data.json").write_text("[]")
    else:
        edit_table(root, "ego_pose", lambda rows: [r.pop("translation") for r in rows[:5]])
    out = tmp_path / "bags"
    res = subprocess.run(CLI + ["convert", "--dataroot", str(root), "--out", str(out),
                                "--workers", "1", "--quiet"], capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, \
        res.stderr
    left = list(out.iterdir()) if out.exists() else []
    assert not [p for p in left if p.name.startswith(".partial")], left
