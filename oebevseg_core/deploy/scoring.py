"""`oebevseg eval`: both metrics of one or several checkpoints or exported models over a
split, each loaded through ``backends`` and scored by ``engine.evaluate``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from oebevseg_core.deploy.backends import load_model
from oebevseg_core.engine.evaluate import Scores, eval_config, eval_loader, evaluate_model
from oebevseg_core.instances import InstanceConfig


def evaluate_checkpoints(checkpoints: list[Path], dataroot: str, version: str, split: str,
                         rasterization: str = "center", device: str = "auto",
                         batch_size: int = 1, workers: int = 0, bf16: bool = False,
                         progress: bool = True,
                         instances: InstanceConfig = InstanceConfig(),
                         backend: str = "auto", bev_frame: str = "ego",
                         say: Callable[[str], None] | None = None) -> dict[str, Scores]:
    """Both metrics of each checkpoint (or exported model, through ``backend``:
    ``deploy.backends``) over ``split``, on a grid in ``bev_frame`` (base_link, or SimpleBEV's
    front-camera grid: data.targets.BEV_FRAMES); the devkit is loaded once.

    On a camera's grid, a model trained with its samples laid out in camera planes
    (``TrainConfig.reference_frame``) is given its inputs in that plane and predicts on the
    grid itself, as the released code evaluates; any other model predicts in base_link and
    its outputs are resampled (``engine.batch.outputs_in_frame``). ``say`` hears which, per
    model."""
    from oebevseg_core.data.nuscenes_dataset import load_nuscenes
    from oebevseg_core.engine.config import trained_reference_frame
    from oebevseg_core.engine.device import resolve_device

    dev = resolve_device(device)
    nusc = load_nuscenes(dataroot, version)
    results = {}
    for path in checkpoints:
        model, extra = load_model(path, dev, backend, bf16=bf16)
        cfg = eval_config(dataroot, version, rasterization)
        in_plane = bev_frame != "ego" and trained_reference_frame(extra) != "ego"
        if say is not None and bev_frame != "ego":
            say(f"{path}: " + ("inputs given in the grid's plane (trained in camera planes)"
                               if in_plane else "outputs in base_link, resampled onto the grid"))
        loader = eval_loader(model, cfg, split, batch_size, workers, nusc=nusc,
                             bev_frame=bev_frame, inputs_in_plane=in_plane)
        if len(loader.dataset) == 0:
            raise ValueError(f"split {split!r} of {dataroot} has no keyframes")
        name = str(path) if str(path) not in results else f"{path}#{len(results)}"
        results[name] = evaluate_model(model, loader, dev, bf16=bf16, progress=progress,
                                       instances=instances)
    return results


__all__ = ["evaluate_checkpoints"]
