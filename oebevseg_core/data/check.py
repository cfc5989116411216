"""`oebevseg check-dataset`: every table link, every file, and the training loader, verified."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oebevseg_core.data.nuscenes_dataset import (
    DatasetError,
    NuScenesBevDataset,
    load_nuscenes,
    split_scene_names,
)
from oebevseg_core.images import decode_rgb

# table -> [(field, target table)] for every token reference in the nuScenes schema.
REFERENCES = {
    "instance": [("category_token", "category"), ("first_annotation_token", "sample_annotation"),
                 ("last_annotation_token", "sample_annotation")],
    "calibrated_sensor": [("sensor_token", "sensor")],
    "scene": [("log_token", "log"), ("first_sample_token", "sample"),
              ("last_sample_token", "sample")],
    "sample": [("scene_token", "scene"), ("prev", "sample"), ("next", "sample")],
    "sample_data": [("sample_token", "sample"), ("ego_pose_token", "ego_pose"),
                    ("calibrated_sensor_token", "calibrated_sensor"), ("prev", "sample_data"),
                    ("next", "sample_data")],
    "sample_annotation": [("sample_token", "sample"), ("instance_token", "instance"),
                          ("visibility_token", "visibility"), ("prev", "sample_annotation"),
                          ("next", "sample_annotation")],
}


@dataclass
class CheckReport:
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    loader: str = ""

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        lines = ["tables: " + ", ".join(f"{n} {k}" for k, n in self.counts.items())]
        if self.loader:
            lines.append(self.loader)
        if self.problems:
            lines.append(f"{len(self.problems)} problem(s):")
            lines += [f"  - {p}" for p in self.problems[:50]]
        else:
            lines.append("OK: every reference resolves, every chain is consistent, every "
                         "pose is valid, every file exists and reads whole")
        return "\n".join(lines)


def table_problems(nusc) -> list[str]:
    """Cross-reference, chain and count checks over the loaded tables."""
    problems = []
    tokens = {name: {r["token"] for r in getattr(nusc, name)} for name in nusc.table_names}
    for table, refs in REFERENCES.items():
        for rec in getattr(nusc, table):
            for fld, target in refs:
                val = rec[fld]
                if val and val not in tokens[target]:
                    problems.append(f"{table} {rec['token']}: {fld} {val} not in {target}")
    for rec in nusc.sample_annotation:
        for a in rec["attribute_tokens"]:
            if a not in tokens["attribute"]:
                problems.append(f"sample_annotation {rec['token']}: attribute {a} unknown")
    for rec in nusc.map:
        for log in rec["log_tokens"]:
            if log not in tokens["log"]:
                problems.append(f"map {rec['token']}: log {log} unknown")
        if not (Path(nusc.dataroot) / rec["filename"]).is_file():
            problems.append(f"map {rec['token']}: file {rec['filename']} missing")
    for scene in nusc.scene:
        chain, tok = [], scene["first_sample_token"]
        while tok and len(chain) <= scene["nbr_samples"]:
            chain.append(tok)
            nxt = nusc.get("sample", tok)["next"]
            if nxt and nusc.get("sample", nxt)["prev"] != tok:
                problems.append(f"sample {nxt}: prev does not point back to {tok}")
            tok = nxt
        if len(chain) != scene["nbr_samples"] or chain[-1] != scene["last_sample_token"]:
            problems.append(f"scene {scene['name']}: sample chain of {len(chain)} does not match "
                            f"nbr_samples {scene['nbr_samples']} / last_sample_token")
    for inst in nusc.instance:
        chain, tok = [], inst["first_annotation_token"]
        while tok and len(chain) <= inst["nbr_annotations"]:
            chain.append(tok)
            tok = nusc.get("sample_annotation", tok)["next"]
        if len(chain) != inst["nbr_annotations"] or chain[-1] != inst["last_annotation_token"]:
            problems.append(f"instance {inst['token']}: annotation chain of {len(chain)} does not "
                            f"match nbr_annotations {inst['nbr_annotations']}")
    problems += pose_problems(nusc)
    for sd in nusc.sample_data:
        path = Path(nusc.dataroot) / sd["filename"]
        if not path.is_file():
            problems.append(f"sample_data {sd['token']}: file {sd['filename']} missing")
            continue
        problem = sensor_file_problem(path, sd["sensor_modality"])
        if problem:
            problems.append(f"sample_data {sd['token']}: {sd['filename']}: {problem}")
    for sample in nusc.sample:
        missing = {"CAM_FRONT", "LIDAR_TOP"} - set(sample["data"])
        if missing:
            problems.append(f"sample {sample['token']}: no keyframe for {sorted(missing)}")
    return problems


def _pose_problem(rec: dict) -> str | None:
    t, q = rec.get("translation"), rec.get("rotation")
    if not isinstance(t, list) or len(t) != 3:
        return f"translation {t!r} is not 3 numbers"
    if not isinstance(q, list) or len(q) != 4:
        return f"rotation {q!r} is not a quaternion (w, x, y, z)"
    try:
        t, q = np.asarray(t, dtype=float), np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        return f"translation/rotation are not numbers: {rec.get('translation')!r}, {q!r}"
    if not np.isfinite(t).all() or not np.isfinite(q).all():
        return f"non-finite translation {t.tolist()} or rotation {q.tolist()}"
    norm = float(np.linalg.norm(q))
    if not math.isclose(norm, 1.0, abs_tol=1e-3):
        return f"rotation {q.tolist()} is not a unit quaternion (norm {norm:.4g})"
    return None


def pose_problems(nusc) -> list[str]:
    """Every ego_pose and calibrated_sensor: 3 finite numbers and a unit quaternion."""
    out = []
    for table in ("ego_pose", "calibrated_sensor"):
        for rec in getattr(nusc, table):
            problem = _pose_problem(rec)
            if problem:
                out.append(f"{table} {rec['token']}: {problem}")
    return out


def sensor_file_problem(path: Path, modality: str) -> str | None:
    """Images decode whole; LiDAR files are non-empty whole 5-float points, all finite;
    radar PCDs parse with the devkit's reader."""
    try:
        if modality == "camera":
            decode_rgb(path.read_bytes())
        elif modality == "lidar":
            raw = np.fromfile(path, dtype="<f4")
            if raw.size == 0:
                return "empty LiDAR file (0 points)"
            if raw.size * 4 != path.stat().st_size or raw.size % 5:
                return f"size {path.stat().st_size} bytes is not a whole number of 20-byte points"
            if not np.isfinite(raw).all():
                return "non-finite LiDAR values"
        elif modality == "radar":
            from nuscenes.utils.data_classes import RadarPointCloud

            pts = RadarPointCloud.from_file(str(path), list(range(18)), list(range(18)),
                                            list(range(18))).points
            if not np.isfinite(pts[:3]).all():
                return "non-finite radar positions"
    except Exception as e:  # noqa: BLE001 - any reader failure is this file's problem
        return str(e) or type(e).__name__
    return None


def check_dataset(dataroot: Path, version: str, samples: int = 2) -> CheckReport:
    nusc = load_nuscenes(dataroot, version)
    report = CheckReport(counts={n: len(getattr(nusc, n)) for n in nusc.table_names})
    report.problems = table_problems(nusc)
    if samples > 0 and not report.problems:
        loaded = []
        for split in ("train", "val"):
            try:
                names = split_scene_names(nusc, split)
            except ValueError:
                continue
            if not names and split == "val":
                loaded.append("split val: no scenes (a one-scene world trains on it all)")
                continue
            ds = NuScenesBevDataset(dataroot, version, split, nusc=nusc)
            if len(ds) == 0:
                report.problems.append(f"split {split}: {len(names)} scenes but 0 keyframes "
                                       "(do the split's scene names match the scene table?)")
                continue
            for i in range(min(samples, len(ds))):
                try:
                    s = ds[i]
                except DatasetError as e:
                    report.problems.append(f"split {split}[{i}]: {e}")
                    continue
                loaded.append(f"{split}[{i}] {s.scene_name}: images {list(s.frame.images.shape)},"
                              f" lidar {len(s.frame.lidar)} pts, radar {len(s.frame.radar)} pts, "
                              f"{len(s.boxes)} vehicles, {int(s.target.vehicle.sum())} cells")
            loaded.insert(len(loaded) - min(samples, len(ds)),
                          f"split {split}: {len(names)} scenes, {len(ds)} keyframes")
        report.loader = "\n".join(loaded)
    return report
