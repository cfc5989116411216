"""`oebevseg eval` and `oebevseg visualize` from the command line, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np

from oebevseg_core.engine.batch import predict
from oebevseg_core.engine.checkpoint import load_checkpoint
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import open_split
from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from tests.clitools import run_main
from tests.core.engine.conftest import WORLD

CLI = [sys.executable, "-m", "oebevseg_ros.cli"]


def test_eval_prints_the_table_and_writes_json(train_world, trained_run, tmp_path):
    out = tmp_path / "iou.json"
    ckpts = [str(trained_run / "last.pt"), str(trained_run / "best.pt")]
    res = subprocess.run(CLI + ["eval", "--checkpoint", *ckpts, "--dataroot", str(train_world),
                                "--version", WORLD.version, "--json", str(out), "--quiet"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "visibility filtered" in res.stdout and "unfiltered" in res.stdout
    assert "last.pt" in res.stdout and "best.pt" in res.stdout  # side by side
    data = json.loads(out.read_text())
    assert data["split"] == "val" and data["rasterization"] == "center"
    got = data["checkpoints"][ckpts[0]]
    assert set(got["iou"]) == {"unfiltered", "filtered"}
    assert set(got["iou"]["filtered"]) == {"0-20", "20-35", "35-50", "all"}
    assert got["frames"] == 4
    # The same numbers from the library: predict() over the split, then the metric.
    model, _ = load_checkpoint(ckpts[0])
    model.eval()
    ds = open_split(TrainConfig(dataroot=str(train_world), version=WORLD.version), model.cfg,
                    "val")
    counts = IoUCounts(model.cfg.grid)
    for i in range(len(ds)):
        s = ds[i]
        counts.update(predicted_cells(predict(model, [s.frame])[0].vehicle_prob),
                      s.target.vehicle, s.target.visibility)
    assert counts.to_dict()["intersection"] == got["intersection"]
    assert counts.to_dict()["union"] == got["union"]


def test_eval_simplebev_rasterisation_is_named_in_the_table(train_world, trained_run):
    res = subprocess.run(CLI + ["eval", "--checkpoint", str(trained_run / "last.pt"),
                                "--dataroot", str(train_world), "--version", WORLD.version,
                                "--rasterization", "simplebev", "--quiet"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "SimpleBEV (fillPoly)" in res.stdout


def test_eval_and_train_refuse_bad_arguments(train_world, trained_run, tmp_path, capsys):
    base = ["--dataroot", str(train_world), "--version", WORLD.version]
    cases = [
        (["eval", "--checkpoint", str(trained_run / "last.pt"), *base, "--split", "nope"],
         "split 'nope'"),
        (["eval", "--checkpoint", str(trained_run / "last.pt"), *base, "--device", "cuda:7"],
         "cuda"),
        (["train", "--out", str(tmp_path / "r"), *base, "--lr", "nan"], "finite"),
        (["train", "--out", str(tmp_path / "r"), *base, "--steps", "0"], "steps must be >= 1"),
        (["train", "--out", str(tmp_path / "r"), *base, "--image-size", "100x200"],
         "multiples of 16"),
        (["train", "--out", "", *base], "--out is empty"),
        (["train", "--out", str(trained_run), *base], "already holds a run"),
    ]
    for args, message in cases:
        res = run_main(capsys, *args)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert message in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)


def test_visualize_writes_one_png_per_sample(train_world, trained_run, tmp_path):
    out = tmp_path / "pics"
    res = subprocess.run(CLI + ["visualize", "--checkpoint", str(trained_run / "best.pt"),
                                "--dataroot", str(train_world), "--version", WORLD.version,
                                "--samples", "2", "--out", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 2
    img = cv2.imread(str(pngs[0]))
    assert img is not None and img.shape[0] > 400 and img.shape[1] >= 1200
    assert np.unique(img.reshape(-1, 3), axis=0).shape[0] > 50  # a real picture


def test_eval_takes_the_checkpoint_flag_repeated_as_well_as_a_list():
    from oebevseg_ros.cli import build_parser

    base = ["eval", "--dataroot", "d"]
    repeated = build_parser().parse_args(base + ["--checkpoint", "a.pt", "--checkpoint", "b.pt"])
    listed = build_parser().parse_args(base + ["--checkpoint", "a.pt", "b.pt"])
    assert repeated.checkpoint == listed.checkpoint == ["a.pt", "b.pt"]
