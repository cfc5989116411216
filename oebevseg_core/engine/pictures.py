"""`oebevseg visualize`: per keyframe, the six cameras, the BEV prediction beside the ground
truth (forward up, ego marked, zone rings), the center heatmap and per-cell errors, in the
spirit of the paper's Figs. 6-8."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from oebevseg_core.engine.metric import predicted_cells
from oebevseg_core.grid import BevGrid
from oebevseg_core.viz import (
    PREDICTION_COLOUR,
    TRUTH_COLOUR,
    cameras_picture,
    draw_boxes,
    heatmap_picture,
    label,
    outcome_picture,
    truth_picture,
)


def prediction_sheet(images: np.ndarray, vehicle_prob: np.ndarray, center: np.ndarray,
                     grid: BevGrid, visibility: np.ndarray | None = None,
                     target_center: np.ndarray | None = None, title: str = "",
                     what: str = "vehicle probability", predicted_boxes=(),
                     true_boxes=()) -> np.ndarray:
    """One RGB sheet: the six cameras on top; below, the prediction (with the vehicle boxes,
    ``(x, y, yaw, length, width)``, predicted in orange and true in green, when given), the
    ground truth (by visibility level, when given), per-cell errors and the center
    heatmap."""
    cams = cameras_picture(images, width=400)
    first = heatmap_picture(vehicle_prob, grid, 2)
    first = draw_boxes(first, true_boxes, grid, 2, TRUTH_COLOUR)
    first = draw_boxes(first, predicted_boxes, grid, 2, PREDICTION_COLOUR)
    tiles = [label(first, what + (" + boxes: predicted, true" if len(predicted_boxes) or
                                   len(true_boxes) else ""))]
    if visibility is not None:
        tiles.append(label(truth_picture(visibility, grid, target_center, 2),
                           "ground truth (by visibility)"))
        tiles.append(label(outcome_picture(predicted_cells(vehicle_prob), visibility > 0, grid,
                                           2), "hit / false pos. (red) / false neg. (blue)"))
    tiles.append(label(heatmap_picture(center, grid, 2), "center heatmap"))
    row = np.concatenate(tiles, axis=1)
    w = cams.shape[1]
    row = cv2.resize(row, (w, int(round(row.shape[0] * w / row.shape[1]))),
                     interpolation=cv2.INTER_AREA)
    sheet = np.concatenate([cams, row], axis=0)
    if title:
        sheet = label(np.pad(sheet, ((24, 0), (0, 0), (0, 0))), title)
    return sheet


def visualize(checkpoint: Path, dataroot: str, version: str, split: str, out_dir: Path,
              samples: int = 4, device: str = "auto") -> list[Path]:
    from oebevseg_core.engine.batch import predict
    from oebevseg_core.engine.checkpoint import load_checkpoint
    from oebevseg_core.engine.config import TrainConfig
    from oebevseg_core.engine.data import open_split
    from oebevseg_core.engine.device import resolve_device
    from oebevseg_core.util.files import write_png

    model, _ = load_checkpoint(checkpoint, map_location=resolve_device(device))
    model.eval()
    ds = open_split(TrainConfig(dataroot=dataroot, version=version), model.cfg, split)
    if len(ds) == 0:
        raise ValueError(f"split {split!r} of {dataroot} has no keyframes")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} exists and is not a directory")
    paths = []
    for i in np.linspace(0, len(ds) - 1, min(samples, len(ds))).round().astype(int):
        s = ds[int(i)]
        pred = predict(model, [s.frame])[0]
        sheet = prediction_sheet(s.frame.images, pred.vehicle_prob, pred.center,
                                 model.cfg.grid, s.target.visibility, s.target.center,
                                 f"{s.scene_name} {s.sample_token}")
        paths.append(write_png(out_dir / f"{i:04d}_{s.sample_token}.png", sheet))
    return paths
