"""`oebevseg check-dataset`: every table link, every file, and the training loader, verified."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from oebevseg_core.data.nuscenes_dataset import (
    NuScenesBevDataset,
    load_nuscenes,
    split_scene_names,
)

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
            lines.append("OK: every reference resolves, every chain is consistent, "
                         "every file exists")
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
    for sd in nusc.sample_data:
        if not (Path(nusc.dataroot) / sd["filename"]).is_file():
            problems.append(f"sample_data {sd['token']}: file {sd['filename']} missing")
    for sample in nusc.sample:
        missing = {"CAM_FRONT", "LIDAR_TOP"} - set(sample["data"])
        if missing:
            problems.append(f"sample {sample['token']}: no keyframe for {sorted(missing)}")
    return problems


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
            ds = NuScenesBevDataset(dataroot, version, split, nusc=nusc)
            for i in range(min(samples, len(ds))):
                s = ds[i]
                loaded.append(f"{split}[{i}] {s.scene_name}: images {list(s.frame.images.shape)},"
                              f" lidar {len(s.frame.lidar)} pts, radar {len(s.frame.radar)} pts, "
                              f"{len(s.boxes)} vehicles, {int(s.target.vehicle.sum())} cells")
            loaded.insert(len(loaded) - min(samples, len(ds)),
                          f"split {split}: {len(names)} scenes, {len(ds)} keyframes")
        report.loader = "\n".join(loaded)
    return report
