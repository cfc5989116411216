"""What every `oebevseg` command shares: the help format (every flag with its help and
default), one spelling for image sizes and for booleans, the dataset version, JSON output."""

from __future__ import annotations

import argparse
from pathlib import Path

from oebevseg_core.util.argtypes import file_path, image_size, int_at_least, non_negative_int

IMAGE_SIZE_HELP = "WIDTHxHEIGHT in pixels, e.g. 1600x900"


class Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each flag's default (where it has one worth showing)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default is None or action.default is False or \
                action.default is argparse.SUPPRESS or "%(default)" in text or \
                action.option_strings == [] and action.nargs in ("+", "*"):
            return text
        return f"{text} (default: %(default)s)"


def add_parser(sub, name: str, help: str, func, writes=None) -> argparse.ArgumentParser:
    """``writes(args)``: the output directory the command writes, which it then holds
    exclusively while it runs (``oebevseg_core.util.lock``); None for none."""
    p = sub.add_parser(name, help=help, description=help, formatter_class=Formatter)
    p.set_defaults(func=func, writes=writes)
    return p


def out_dir(args: argparse.Namespace):
    """``--out``, the output of most writing commands."""
    return args.out


def add_dataset(p: argparse.ArgumentParser) -> None:
    """--dataroot and --version (default: the one version the dataroot holds)."""
    p.add_argument("--dataroot", required=True, help="nuScenes dataroot")
    p.add_argument("--version", default=None,
                   help="nuScenes version (table directory) under the dataroot; default: the "
                        "one it holds")


def add_world(p: argparse.ArgumentParser, seed_help: str) -> None:
    """The synthetic world's size and seed (`synth` and `demo`)."""
    p.add_argument("--scenes", type=int_at_least(1), default=4, help="scenes")
    p.add_argument("--samples-per-scene", type=int_at_least(2), default=10,
                   help="keyframes per scene")
    p.add_argument("--seed", type=non_negative_int, default=0, help=seed_help)
    p.add_argument("--image-size", type=image_size, default="1600x900", metavar="WxH",
                   help=f"camera images, {IMAGE_SIZE_HELP}")


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_force(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace {what} this command wrote before")


def add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=file_path, default=None,
                   help="also write the table as JSON to this file")


def add_bool(p: argparse.ArgumentParser, flag: str, help: str, default=False) -> None:
    """``--flag`` / ``--no-flag``, the one form of every boolean option."""
    p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help)


def add_backend(p: argparse.ArgumentParser, help: str = "pytorch runs checkpoints (.pt), "
                "onnxruntime models written by `oebevseg export` (.onnx); auto: by the "
                "suffix") -> None:
    """--backend: which runtime runs the model (``oebevseg_core.deploy.backends``)."""
    from oebevseg_core.deploy import BACKENDS

    p.add_argument("--backend", choices=BACKENDS, default="auto", help=help)


def version_of(args: argparse.Namespace) -> str:
    from oebevseg_core.data.nuscenes_dataset import dataset_version

    return dataset_version(args.dataroot, args.version)


def write_json(path: str | None, text: str) -> None:
    if path:
        from oebevseg_core.util.files import write_text_atomic

        write_text_atomic(Path(path), text)
        print(f"wrote {path}")


def add_instance_args(p: argparse.ArgumentParser) -> None:
    """How vehicles are grouped from the heads (``oebevseg_core.instances``)."""
    from oebevseg_core.instances import InstanceConfig

    d = InstanceConfig()
    p.add_argument("--peak-kernel", type=int_at_least(1), default=d.kernel, metavar="CELLS",
                   help="vehicle centres: maxima over this odd square of cells")
    p.add_argument("--peak-threshold", type=float, default=d.threshold, metavar="HEAT",
                   help="vehicle centres: heat above this, in [0, 1)")


def instance_config(args: argparse.Namespace):
    """The InstanceConfig the flags ask for; ValueError names a bad one."""
    from oebevseg_core.instances import InstanceConfig

    return InstanceConfig(kernel=args.peak_kernel, threshold=args.peak_threshold)
