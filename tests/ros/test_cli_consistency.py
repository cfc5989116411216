"""One command line: one image-size order, one boolean form, the dataset version found, every
flag with help and its default shown, --resume alone continuing a run, bev_node's --help."""

import argparse
import re
import subprocess
import sys

import pytest

from oebevseg_core.data.nuscenes_dataset import DatasetError, dataset_version
from oebevseg_core.models.config import MODALITIES, PRESETS, TRAINED_PRESETS
from oebevseg_ros.cli import build_parser, data
from oebevseg_ros.cli.train_args import model_config_from
from tests.clitools import run_main


def subparsers() -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in build_parser()._actions
                  if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_the_parser_s_spelled_out_choices_are_the_library_s():
    assert data.SUMMARY_PRESETS == TRAINED_PRESETS
    assert set(TRAINED_PRESETS) <= set(PRESETS)
    assert data.MODALITY_CHOICES == MODALITIES


def test_every_flag_has_help_and_help_shows_its_default():
    for name, p in subparsers().items():
        text = re.sub(r"\s+", " ", p.format_help())
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"{name} {a.option_strings or a.dest} has no help"
            shown = a.default not in (None, False) and a.nargs not in ("+", "*")
            if shown:
                assert f"(default: {a.default}" in text or "default: " in a.help, \
                    (name, a.dest)


def test_image_size_is_width_x_height_everywhere():
    for name, p in subparsers().items():
        for a in p._actions:
            if "--image-size" in a.option_strings:
                assert a.metavar == "WxH" and "WIDTHxHEIGHT" in a.help, name
    p = build_parser()
    assert p.parse_args(["synth", "--out", "x", "--image-size", "1600x900"]).image_size == \
        (1600, 900)
    args = p.parse_args(["train", "--out", "x", "--preset", "cpu", "--image-size", "800x448"])
    assert model_config_from(args).image_hw == (448, 800)


def test_an_image_size_of_nothing_is_refused_in_one_line(capsys):
    for size in ("0x900", "1600x-5"):
        out = run_main(capsys, "synth", "--out", "x", "--image-size", size)
        assert out.returncode == 2 and f"image size must be at least 1x1, got '{size}'" in \
            out.stderr and "Traceback" not in out.stderr, out.stderr


def test_train_names_the_multiple_of_16_it_needs(capsys):
    out = run_main(capsys, "train", "--out", "x", "--image-size", "1600x900")
    assert out.returncode == 2 and "width and height must be positive multiples of 16" \
        in out.stderr


@pytest.mark.parametrize("command", [
    ["train", "--out", "x"], ["eval", "--checkpoint", "c.pt", "--dataroot", "d"],
    ["eval-bag", "--checkpoint", "c", "--bag", "b", "--out", "o"]])
def test_booleans_take_one_form_everywhere(command, capsys):
    p = build_parser()
    assert p.parse_args(command + ["--bf16"]).bf16 is True
    assert p.parse_args(command + ["--no-bf16"]).bf16 is False
    out = run_main(capsys, *command, "--bf16", "true")
    assert out.returncode == 2 and "unrecognized arguments: true" in out.stderr


def test_the_version_is_the_one_the_dataroot_holds(tmp_path):
    with pytest.raises(DatasetError, match="holds no version"):
        dataset_version(tmp_path)
    for v in ("v1.0-mini", "v1.0-trainval"):
        (tmp_path / v).mkdir()
        (tmp_path / v / "sample.json").write_text("[]")
        if v == "v1.0-mini":
            assert dataset_version(tmp_path) == "v1.0-mini"
    with pytest.raises(DatasetError, match="holds versions v1.0-mini, v1.0-trainval: name one"):
        dataset_version(tmp_path)
    assert dataset_version(tmp_path, "v1.0-trainval") == "v1.0-trainval"
    for version in (None, "v1.0-mini"):  # a version named does not excuse a missing root
        with pytest.raises(DatasetError, match="does not exist"):
            dataset_version(tmp_path / "nowhere", version)
    with pytest.raises(DatasetError, match="dataroot is empty"):
        dataset_version("", "v1.0-mini")


def test_eval_finds_the_version_of_a_fresh_world(synth_root, capsys):
    out = run_main(capsys, "eval", "--checkpoint", synth_root / "missing.pt", "--dataroot",
                   synth_root, "--quiet")
    # The version was found (the devkit loaded the world); what stops it is the checkpoint.
    assert out.returncode == 2 and "missing.pt does not exist" in out.stderr, out.stderr


@pytest.mark.parametrize("argv", [["--help"], ["-h"], ["--ros-args", "--help"]])
def test_bev_node_help_prints_usage(argv):
    out = subprocess.run([sys.executable, "-m", "oebevseg_ros.bev_node", *argv],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: bev_node") and "checkpoint" in out.stdout
    assert "rig_calibration" in out.stdout and out.stderr == ""
