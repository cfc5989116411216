"""`oebevseg eval`: both metrics of one or several checkpoints or exported models over a
split, each loaded through ``backends`` and scored by ``engine.evaluate``."""

from __future__ import annotations

from pathlib import Path

from oebevseg_core.deploy.backends import load_model
from oebevseg_core.engine.evaluate import Scores, eval_config, eval_loader, evaluate_model
from oebevseg_core.instances import InstanceConfig


def evaluate_checkpoints(checkpoints: list[Path], dataroot: str, version: str, split: str,
                         rasterization: str = "center", device: str = "auto",
                         batch_size: int = 1, workers: int = 0, bf16: bool = False,
                         progress: bool = True,
                         instances: InstanceConfig = InstanceConfig(),
                         backend: str = "auto", bev_frame: str = "ego"
                         ) -> dict[str, Scores]:
    """Both metrics of each checkpoint (or exported model, through ``backend``:
    ``deploy.backends``) over ``split``, on a grid in ``bev_frame`` (base_link, or SimpleBEV's
    front-camera grid: data.targets.BEV_FRAMES); the devkit is loaded once."""
    from oebevseg_core.data.nuscenes_dataset import load_nuscenes
    from oebevseg_core.engine.device import resolve_device

    dev = resolve_device(device)
    nusc = load_nuscenes(dataroot, version)
    results = {}
    for path in checkpoints:
        model, _ = load_model(path, dev, backend, bf16=bf16)
        cfg = eval_config(dataroot, version, rasterization)
        loader = eval_loader(model, cfg, split, batch_size, workers, nusc=nusc,
                             bev_frame=bev_frame)
        if len(loader.dataset) == 0:
            raise ValueError(f"split {split!r} of {dataroot} has no keyframes")
        name = str(path) if str(path) not in results else f"{path}#{len(results)}"
        results[name] = evaluate_model(model, loader, dev, bf16=bf16, progress=progress,
                                       instances=instances)
    return results


__all__ = ["evaluate_checkpoints"]
