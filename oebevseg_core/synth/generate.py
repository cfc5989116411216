"""`oebevseg synth`: write a whole synthetic dataset, scenes in parallel, atomically."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from oebevseg_core.data.nuscenes_dataset import SPLITS_FILE, TABLES
from oebevseg_core.rig import build_rig
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.scene_writer import generate_scene
from oebevseg_core.synth.tables import static_tables
from oebevseg_core.util.safety import check_replaceable

MARKER = "synth_config.json"  # written last into every synthetic dataroot


def is_synthetic_world(path: Path) -> bool:
    """Whether ``path`` is a dataroot `oebevseg synth` wrote (its marker file is there)."""
    return (Path(path) / MARKER).is_file()


def split_scenes(names: list[str], val_fraction: float) -> dict[str, list[str]]:
    """Scene-based split: the last ``val_fraction`` of scenes (at least one if any) are val."""
    n_val = int(round(len(names) * val_fraction))
    if val_fraction > 0 and len(names) > 1:
        n_val = max(n_val, 1)
    n_val = min(n_val, len(names) - 1)
    return {"train": names[:len(names) - n_val], "val": names[len(names) - n_val:]}


def _scene_job(args):
    cfg, index, out, static = args
    return index, generate_scene(cfg, index, Path(out), static)


def generate(cfg: SynthConfig, out: Path, force: bool = False, progress: bool = True) -> Path:
    """Write the dataset to ``out`` (a nuScenes dataroot). Returns ``out``.

    Everything is written to a sibling temporary directory that replaces ``out`` only when
    complete, so an interrupted run never leaves a dataset that looks whole.
    """
    out = check_replaceable(out, is_synthetic_world, "a synthetic world", force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        static = static_tables(cfg.seed, build_rig(cfg.image_width, cfg.image_height))
        tables = {name: list(static.get(name, [])) for name in TABLES}
        workers = cfg.workers or min(os.cpu_count() or 1, cfg.scenes)
        jobs = [(cfg, i, str(tmp), static) for i in range(cfg.scenes)]
        results = {}
        bar = tqdm(total=cfg.scenes, desc="synth scenes", unit="scene", disable=not progress)
        if workers > 1:
            with ProcessPoolExecutor(workers) as pool:
                for index, rows in pool.map(_scene_job, jobs):
                    results[index] = rows
                    bar.update()
        else:
            for job in jobs:
                index, rows = _scene_job(job)
                results[index] = rows
                bar.update()
        bar.close()
        for index in sorted(results):
            for name, rows in results[index].items():
                tables[name].extend(rows)
        table_dir = tmp / cfg.version
        table_dir.mkdir()
        for name in TABLES:
            (table_dir / f"{name}.json").write_text(json.dumps(tables[name], indent=0))
        names = [s["name"] for s in tables["scene"]]
        (table_dir / SPLITS_FILE).write_text(json.dumps(split_scenes(names, cfg.val_fraction),
                                                        indent=1))
        (tmp / MARKER).write_text(json.dumps(cfg.__dict__, indent=1))
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
