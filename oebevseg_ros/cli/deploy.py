"""`oebevseg export`: a checkpoint's network as an ONNX model for onnxruntime, TensorRT and
other runtimes (``oebevseg_core.deploy``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oebevseg_core.util.argtypes import int_at_least
from oebevseg_ros.cli.common import add_force, add_parser


def _output_file(args: argparse.Namespace, suffix: str, what: str, ours, ours_words: str
                 ) -> Path:
    """--out checked: a ``suffix`` file name, not a directory; an existing file only with
    --force and only when ``ours(path)`` reads it as ``ours_words`` (it raises ValueError
    otherwise)."""
    from oebevseg_core.util.safety import RefusedPath

    if str(args.out).strip() == "":
        raise RefusedPath(f"--out is empty; name the {suffix} file to write")
    out = Path(args.out).expanduser()
    if out.is_dir():
        raise RefusedPath(f"--out {args.out} is a directory; name the {suffix} file to write")
    if out.suffix.lower() != suffix:
        raise RefusedPath(f"--out {args.out} must end in {suffix} (the backends pick the "
                          "runtime by the suffix)")
    if out.exists():
        if not args.force:
            raise FileExistsError(f"--out {args.out} exists (pass --force to replace a {what} "
                                  "this command wrote)")
        try:
            ours(out)
        except ValueError:
            raise RefusedPath(f"--out {args.out} is not {ours_words}; --force only replaces "
                              "those, so remove it yourself if you mean it") from None
    return out


def _export_out(args: argparse.Namespace) -> Path:
    from oebevseg_core.deploy.backends import read_metadata

    return _output_file(args, ".onnx", "model", read_metadata,
                        "a model `oebevseg export` wrote")


def _checkpoint_out(args: argparse.Namespace) -> Path:
    from oebevseg_core.engine.checkpoint import read_configs

    return _output_file(args, ".pt", "checkpoint", read_configs, "one of our checkpoints")


def _cmd_export(args: argparse.Namespace) -> int:
    from oebevseg_core.deploy.onnx_export import export_onnx
    from oebevseg_core.engine.checkpoint import load_checkpoint

    out = _export_out(args)
    model, extra = load_checkpoint(args.checkpoint, map_location="cpu")
    report = export_onnx(model, out, extra=extra, opset=args.opset, batch=args.batch,
                         scan=args.scan)
    cfg = model.cfg
    print(f"wrote {report.path}: {report.bytes / 2**20:.1f} MiB, {report.nodes} nodes, opset "
          f"{report.opset}, batch {args.batch}, {cfg.modality.label} at "
          f"{cfg.image_hw[1]}x{cfg.image_hw[0]}, exported in {report.seconds:.1f} s")
    return 0


def _cmd_import_simplebev(args: argparse.Namespace) -> int:
    from oebevseg_core.deploy.simplebev_import import import_simplebev
    from oebevseg_core.models.config import preset
    from oebevseg_core.util.interrupt import signals_raise

    with signals_raise():
        return _import_simplebev(args, preset(args.preset), import_simplebev)


def _import_simplebev(args: argparse.Namespace, cfg, import_simplebev) -> int:
    out = _checkpoint_out(args)
    if args.compare_with is not None:  # before anything is written
        from oebevseg_core.deploy.simplebev_reference import check_checkout

        check_checkout(args.compare_with)
    model, src, state = import_simplebev(args.checkpoint, cfg, out)
    n = sum(p.numel() for p in model.parameters())
    print(f"read {src}: {len(state)} SimpleBEV keys -> {args.preset} "
          f"({cfg.modality.label}, {n / 1e6:.2f} M parameters, {cfg.image_hw[1]}x"
          f"{cfg.image_hw[0]} input)")
    print(f"wrote {out}")
    if args.compare_with is None:
        return 0
    from oebevseg_core.deploy import simplebev_reference as ref

    inputs = ref.example_inputs(cfg, seed=0)
    theirs = ref.run_reference(args.compare_with, cfg, state, inputs)
    diff = ref.differences(ref.run_ours(model, inputs), theirs)
    worst = max(diff.values())
    print(f"against SimpleBEV's own Segnet.forward ({args.compare_with}), six cameras of our "
          "synthetic rig, largest differences: " +
          ", ".join(f"{k} {v:.2e}" for k, v in diff.items()) + " (seg after sigmoid)")
    if worst > ref.TOLERANCE:
        print(f"import-simplebev: the outputs differ by more than {ref.TOLERANCE:g}",
              file=sys.stderr)
        return 1
    print(f"equal within {ref.TOLERANCE:g}")
    return 0


def register(sub) -> None:
    from oebevseg_core.deploy import DEFAULT_OPSET, DEFAULT_SCAN, MIN_OPSET, SCAN_FORMULATIONS

    x = add_parser(sub, "export", "a checkpoint's network as ONNX (standard operators) for "
                                  "onnxruntime, TensorRT and other runtimes", _cmd_export,
                   writes=lambda args: args.out or None)
    x.add_argument("--checkpoint", required=True,
                   help="checkpoint written by `oebevseg train` or `import-simplebev`")
    x.add_argument("--out", required=True, help="the .onnx file to write")
    x.add_argument("--opset", type=int_at_least(MIN_OPSET), default=DEFAULT_OPSET,
                   help=f"ONNX opset (GridSample needs {MIN_OPSET} or later)")
    x.add_argument("--batch", type=int_at_least(1), default=1,
                   help="frames per forward, fixed in the graph")
    x.add_argument("--scan", choices=SCAN_FORMULATIONS, default=DEFAULT_SCAN,
                   help="the selective scan's graph: ONNX Scan loops, or every step unrolled "
                        "(for a runtime without Scan)")
    add_force(x, "a model")

    i = add_parser(sub, "import-simplebev", "SimpleBEV's released checkpoint (model-*.pth) as "
                                            "our checkpoint, optionally checked against "
                                            "SimpleBEV's own code", _cmd_import_simplebev,
                   writes=lambda args: args.out or None)
    i.add_argument("--checkpoint", required=True,
                   help="SimpleBEV's model-<step>.pth, or its directory (the newest step)")
    i.add_argument("--preset", required=True, choices=("simplebev_rgb", "simplebev_rad"),
                   help="camera-only (get_rgb_model.sh) or camera + radar (get_rad_model.sh)")
    i.add_argument("--out", required=True, help="our checkpoint (.pt) to write")
    i.add_argument("--compare-with", metavar="DIR",
                   help="a checkout of aharley/simple_bev: run its Segnet on the same input "
                        "and exit 1 above 1e-4 (needs torchvision, `pip install --no-deps "
                        "torchvision`)")
    add_force(i, "the checkpoint")
