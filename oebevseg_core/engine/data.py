"""Training and evaluation data: NuScenesBevDataset -> the one ``prepare_frame`` (+ targets)
-> a DataLoader, with augmentation (``oebevseg_core.engine.augment``) in the pipeline, never
in the model.

Augmentation draws from a generator seeded by (run seed, epoch, sample index), so a sample's
jitter does not depend on which worker loads it or on where a resumed run restarted. The
sampler hands the dataset ``epoch * len + index`` to make that possible.
"""

from __future__ import annotations

import random
from dataclasses import replace

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from oebevseg_core.data.nuscenes_dataset import BevSample, NuScenesBevDataset
from oebevseg_core.data.targets import (
    CENTER_SIGMA_CELLS,
    boxes_in_frame,
    camera_plane_pose,
    make_target,
    prepare_instances,
    prepare_target,
)
from oebevseg_core.engine.augment import (
    check_mirrorable,
    draw_augmentation,
    frame_in_plane,
    mirror_frame,
    mirror_target,
)
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.geometry import invert_rigid, scale_intrinsics
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.preprocess import ResizeCrop, collate, prepare_frame, resize_crop_plan
from oebevseg_core.types import BevTarget, SensorFrame


def open_split(cfg: TrainConfig, model_cfg: ModelConfig, split: str, nusc=None,
               augment: bool = False, bev_frame: str = "ego") -> NuScenesBevDataset:
    """The devkit dataset of ``split`` with the sensors the modality needs, decoding images
    at the reduction the model's input (at training's largest zoom with ``augment``) allows,
    as eval-bag and the node do; its targets in ``bev_frame`` (data.targets.BEV_FRAMES)."""
    return NuScenesBevDataset(
        cfg.dataroot, cfg.version, split, grid=model_cfg.grid,
        use_lidar=model_cfg.modality.uses_lidar, use_radar=model_cfg.modality.uses_radar,
        lidar_sweeps=model_cfg.lidar_sweeps, radar_sweeps=model_cfg.radar_sweeps,
        radar=model_cfg.radar_reading,
        rasterization=cfg.rasterization, image_hw=model_cfg.decode_hw,
        zoom_max=largest_zoom(cfg, augment), nusc=nusc, bev_frame=bev_frame)


def largest_zoom(cfg: TrainConfig, augment: bool) -> float:
    """The largest zoom the inputs are drawn at: what decoding and the cache must keep."""
    return max(cfg.aug_zoom_max, 1.0) if augment else 1.0


def shrink_frame(frame: SensorFrame, out_hw: tuple[int, int], zoom_max: float) -> SensorFrame:
    """The frame with its images downscaled to what ``out_hw`` at ``zoom_max`` still needs
    (intrinsics follow); the cache keeps this, not the full-size images."""
    s, (rh, rw), _ = resize_crop_plan(frame.image_hw, out_hw, ResizeCrop(zoom=zoom_max))
    if s >= 1.0:
        return frame
    h, w = frame.image_hw
    images = np.stack([cv2.resize(im, (rw, rh), interpolation=cv2.INTER_AREA)
                       for im in frame.images])
    K = scale_intrinsics(frame.intrinsics, rw / w, rh / h)
    return replace(frame, images=images, intrinsics=K)


class BevTrainingData(Dataset):
    """Index ``epoch * len(self) + i`` -> prepared inputs + targets of keyframe i (numpy);
    with ``instances``, also the instance metric's ground truth (evaluation only); where the
    targets are in another plane than base_link, its pose ``ego_T_bev`` (4, 4), which
    ``run_batch`` puts the outputs into, or with ``inputs_in_plane`` the inputs moved into
    that plane too (for a model trained in camera planes: ``TrainConfig.reference_frame``),
    and no ``ego_T_bev``."""

    def __init__(self, dataset: NuScenesBevDataset, model_cfg: ModelConfig, cfg: TrainConfig,
                 augment: bool, instances: bool = False, inputs_in_plane: bool = False
                 ) -> None:
        if augment:
            check_mirrorable(model_cfg.grid, cfg)
        if augment and getattr(dataset, "bev_frame", "ego") != "ego":
            raise ValueError(f"BevTrainingData: augmentation lays base_link's scene out "
                             f"itself; targets in {dataset.bev_frame!r} are for evaluation")
        if augment and (instances or inputs_in_plane):
            raise ValueError("BevTrainingData: the instance ground truth and inputs in the "
                             "targets' plane are for evaluation (unaugmented) data")
        self.dataset, self.model_cfg, self.cfg, self.augment = dataset, model_cfg, cfg, augment
        self.instances, self.inputs_in_plane = instances, inputs_in_plane
        self._cache: list[BevSample] | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def fill_cache(self, progress: bool = False) -> None:
        """Decode every keyframe once (images shrunk to what training needs) and keep it."""
        from tqdm import tqdm

        zoom = largest_zoom(self.cfg, self.augment)
        cache = []
        for i in tqdm(range(len(self.dataset)), desc="caching keyframes", disable=not progress,
                      leave=False):
            s = self.dataset[i]
            if self.model_cfg.decode_hw is not None:  # SimpleBEV's models resize the whole
                s = replace(s, frame=shrink_frame(s.frame, self.model_cfg.image_hw, zoom))
            cache.append(s)
        self._cache = cache

    def sample(self, i: int) -> BevSample:
        return self._cache[i] if self._cache is not None else self.dataset[i]

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        epoch, i = divmod(int(index), len(self))
        s = self.sample(i)
        frame, target, place = s.frame, s.target, ResizeCrop()
        if self.augment:
            aug = draw_augmentation(np.random.default_rng([self.cfg.seed, epoch, i]), self.cfg,
                                    len(frame.images), self.model_cfg.image_hw)
            if aug.reference_camera is not None:
                frame, target = self._in_camera_plane(s, aug.reference_camera)
            frame = mirror_frame(frame, aug.flip_x, aug.flip_y)
            target = mirror_target(target, aug.flip_x, aug.flip_y)
            place = aug.cameras
        elif self.inputs_in_plane and s.ego_T_bev is not None:
            frame = frame_in_plane(frame, invert_rigid(s.ego_T_bev))
        out = prepare_frame(frame, self.model_cfg, place) | prepare_target(
            target, self.cfg.visibility_filter)
        if self.instances:
            out |= prepare_instances(target, s.boxes)
        if s.ego_T_bev is not None and not self.inputs_in_plane:
            out["ego_T_bev"] = s.ego_T_bev.astype(np.float32)
        return out

    def _in_camera_plane(self, s: BevSample, camera: int) -> tuple[SensorFrame, BevTarget]:
        """The sample's frame and target laid out in camera ``camera``'s BEV plane: the
        sensors moved, the target drawn again from the boxes moved (as the dataset draws
        base_link's)."""
        ego_T_plane = camera_plane_pose(s.frame.ego_T_cams, camera)
        sigma = getattr(self.dataset, "center_sigma_cells", CENTER_SIGMA_CELLS)
        target = make_target(self.model_cfg.grid, boxes_in_frame(s.boxes, ego_T_plane), sigma,
                             self.cfg.rasterization)
        return frame_in_plane(s.frame, invert_rigid(ego_T_plane)), target


class EpochSampler(DistributedSampler):
    """DistributedSampler (also for one process) that yields ``epoch * n + index`` and can
    start part-way into an epoch, so a resumed run sees the uninterrupted run's order."""

    def __init__(self, data: Dataset, world: int, rank: int, shuffle: bool, seed: int) -> None:
        super().__init__(data, num_replicas=world, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=False)
        self.skip = 0

    def __iter__(self):
        n = len(self.dataset)
        for k, i in enumerate(super().__iter__()):
            if k >= self.skip:
                yield self.epoch * n + i


def seed_worker(worker_id: int) -> None:
    """Each worker's torch / numpy / python RNGs from the loader's per-worker seed."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(data: Dataset, sampler: EpochSampler, batch_size: int, workers: int,
                seed: int, pin_memory: bool) -> DataLoader:
    g = torch.Generator().manual_seed(seed)
    return DataLoader(data, batch_size=batch_size, sampler=sampler, num_workers=workers,
                      collate_fn=collate, pin_memory=pin_memory, drop_last=False,
                      worker_init_fn=seed_worker, generator=g,
                      persistent_workers=False, prefetch_factor=2 if workers else None)
