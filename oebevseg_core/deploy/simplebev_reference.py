"""SimpleBEV's own ``Segnet.forward`` from a checkout of aharley/simple_bev, as its users have
it, beside ours on the same input: how ``import-simplebev --compare-with`` and the committed
equality fixture (tests/fixtures/simplebev_*.npz) hold our port to it.

The checkout is never edited. On a CPU-only machine without network its code needs, at run time
only: torchvision's ``nms``/``qnms`` operator schemas defined before torchvision imports (the
PyPI wheel's C extension does not load on a CPU torch; ResNets need no kernel), a stand-in for
``efficientnet_pytorch`` where it is not installed (only its EfficientNet encoders use it),
``Tensor.cuda`` as a no-op while Segnet is built, torchvision's ResNet constructors without
pretrained weights (the checkpoint's replace them) and ``gridcloud3d`` on the CPU.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
import types
from pathlib import Path

import numpy as np
import torch

from oebevseg_core.engine.examples import rig_arrays
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.types import RADAR_FEATURES

TOLERANCE = 1e-4
OUTPUTS = ("seg", "center", "offset")


class ReferenceCodeError(ValueError):
    """SimpleBEV's code could not be run from the checkout; the message says why."""


def _define_torchvision_ops() -> None:
    lib = torch.library.Library("torchvision", "FRAGMENT")
    for schema in ("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
                   "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"):
        try:
            lib.define(schema)
        except RuntimeError:  # already defined (the extension loaded, or a second call)
            pass
    _define_torchvision_ops.lib = lib  # keep the fragment alive


def _import_torchvision():
    if "torchvision" not in sys.modules:
        _define_torchvision_ops()
    try:
        import torchvision
    except ImportError as e:
        raise ReferenceCodeError(f"SimpleBEV's code needs torchvision ({e}); pip install "
                              "--no-deps torchvision") from None
    return torchvision


def check_checkout(checkout: str | Path) -> Path:
    """The checkout's resolved root, or ReferenceCodeError if it is no simple_bev checkout."""
    if str(checkout).strip() == "":
        raise ReferenceCodeError("--compare-with is empty; name a checkout of "
                                 "aharley/simple_bev")
    root = Path(checkout).expanduser().resolve()
    if not (root / "nets" / "segnet.py").is_file() or not (root / "utils" / "vox.py").is_file():
        raise ReferenceCodeError(f"{checkout} is not a checkout of aharley/simple_bev (no "
                                 "nets/segnet.py and utils/vox.py)")
    return root


@contextlib.contextmanager
def simplebev_code(checkout: str | Path):
    """Import ``nets.segnet`` and ``utils.vox`` / ``utils.geom`` from ``checkout`` with the
    run-time patches above; yields (segnet, vox, geom)."""
    root = check_checkout(checkout)
    tv = _import_torchvision()
    saved_modules = {k: v for k, v in sys.modules.items()
                     if k in ("utils", "nets", "efficientnet_pytorch")
                     or k.startswith(("utils.", "nets."))}
    for k in saved_modules:
        del sys.modules[k]
    stub = None
    try:
        importlib.import_module("efficientnet_pytorch")
    except ImportError:
        stub = types.ModuleType("efficientnet_pytorch")

        class EfficientNet:  # noqa: D401 - a stand-in that refuses to be used
            @staticmethod
            def from_pretrained(*_a, **_k):
                raise ReferenceCodeError("the EfficientNet encoders need efficientnet_pytorch")

        stub.EfficientNet = EfficientNet
        sys.modules["efficientnet_pytorch"] = stub
    patched = []

    def patch(obj, name, value):
        patched.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    def no_weights(ctor):
        return lambda *a, pretrained=False, **k: ctor(*a, weights=None, **k)

    sys.path.insert(0, str(root))
    try:
        for name in ("resnet101", "resnet50"):
            patch(tv.models, name, no_weights(getattr(tv.models, name)))
        basic = importlib.import_module("utils.basic")
        grid = basic.gridcloud3d
        cpu_only = not torch.cuda.is_available()
        patch(basic, "gridcloud3d", lambda *a, device="cuda", **k: grid(
            *a, device="cpu" if cpu_only else device, **k))
        if cpu_only:
            patch(torch.Tensor, "cuda", lambda self, *a, **k: self)
        segnet = importlib.import_module("nets.segnet")
        yield segnet, importlib.import_module("utils.vox"), importlib.import_module("utils.geom")
    finally:
        for obj, name, value in reversed(patched):
            setattr(obj, name, value)
        sys.path.remove(str(root))
        for k in [k for k in sys.modules if k in ("utils", "nets") or
                  k.startswith(("utils.", "nets."))]:
            del sys.modules[k]
        if stub is not None:
            sys.modules.pop("efficientnet_pytorch", None)
        sys.modules.update(saved_modules)


def example_inputs(cfg: ModelConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Six images and a calibration from our synthetic rig (``engine.examples.rig_arrays`` at
    the model's input size), in our camera order: uint8 images (6, 3, H, W) drawn from ``seed``,
    pix_T_cams (6, 3, 3), ego_T_cams (6, 4, 4) and, for the radar preset, sparse radar voxels
    (16 * Y, Z, X) on SimpleBEV's grid."""
    rng = np.random.default_rng(seed)
    h, w = cfg.image_hw
    K, E = rig_arrays(cfg)
    out = {"images": rng.integers(0, 256, (len(K), 3, h, w), dtype=np.uint8),
           "pix_T_cams": K, "ego_T_cams": E}
    if cfg.modality.uses_radar:
        nf, ny, (nz, nx) = len(RADAR_FEATURES), cfg.grid.z_bins, cfg.grid.shape
        occ = rng.random((ny, nz, nx)) < 0.02
        feats = rng.normal(size=(nf, ny, nz, nx)).astype(np.float32) * occ
        out["points_bev"] = feats.reshape(nf * ny, nz, nx)
    return out


def run_reference(checkout: str | Path, cfg: ModelConfig, state: dict[str, torch.Tensor],
                  inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """SimpleBEV's Segnet with ``state`` (its own keys) on ``inputs`` (``example_inputs``):
    sigmoid(seg), center and offset (B=1, C, Z, X), its offset's sign turned to ours."""
    g, (nz, nx), ny = cfg.grid, cfg.grid.shape, cfg.grid.z_bins
    with simplebev_code(checkout) as (segnet, vox, geom):
        centroid = torch.tensor([cfg.scene_centroid], dtype=torch.float32)
        bounds = (g.xmin, g.xmax, g.zmin, g.zmax, g.ymin, g.ymax)
        vox_util = vox.Vox_util(nz, ny, nx, scene_centroid=centroid, bounds=bounds,
                                assert_cube=False)
        radar = cfg.modality.uses_radar
        net = segnet.Segnet(nz, ny, nx, vox_util, use_radar=radar, use_metaradar=radar,
                            do_rgbcompress=True, encoder_type="res101",
                            latent_dim=cfg.feat_channels)
        state = {k.removeprefix("module."): v for k, v in state.items()}  # DataParallel's
        missing, unexpected = net.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ReferenceCodeError(f"the state dict does not fit SimpleBEV's Segnet: missing "
                                  f"{missing[:3]}, unexpected {unexpected[:3]}")
        net.eval()
        order = list(range(len(inputs["images"])))
        order[0], order[cfg.ref_camera] = cfg.ref_camera, 0
        rgb = torch.from_numpy(inputs["images"][order]).float()[None] / 255.0 - 0.5
        K = torch.from_numpy(inputs["pix_T_cams"][order]).float()
        pix_T_cams = geom.merge_intrinsics(*geom.split_intrinsics(K))[None]
        velo_T_cams = torch.from_numpy(inputs["ego_T_cams"][order]).float()[None]
        cam0_T_camXs = geom.get_camM_T_camXs(velo_T_cams, ind=0)
        rad = None
        if radar:
            pts = torch.from_numpy(inputs["points_bev"])
            rad = pts.view(len(RADAR_FEATURES), ny, nz, nx).permute(0, 2, 1, 3)[None]
        with torch.no_grad():
            _, _, seg, center, offset = net(rgb, pix_T_cams, cam0_T_camXs, vox_util, rad)
    return {"seg": torch.sigmoid(seg).numpy(), "center": center.numpy(),
            "offset": -offset.numpy()}


def run_ours(model, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Our SimpleBev's native outputs on the same inputs, as ``run_reference`` gives them."""
    args = [torch.from_numpy(inputs["images"]).float()[None] / 255.0,
            torch.from_numpy(inputs["pix_T_cams"])[None],
            torch.from_numpy(inputs["ego_T_cams"])[None]]
    pts = inputs.get("points_bev")
    with torch.no_grad():
        out = model.forward_native(*args, None if pts is None else torch.from_numpy(pts)[None])
    return {"seg": torch.sigmoid(out["seg"]).numpy(), "center": out["center"].numpy(),
            "offset": out["offset"].numpy()}


def differences(ours: dict[str, np.ndarray], theirs: dict[str, np.ndarray]) -> dict[str, float]:
    """The largest absolute difference of each output."""
    return {k: float(np.abs(ours[k].astype(np.float64) - theirs[k]).max()) for k in OUTPUTS}
