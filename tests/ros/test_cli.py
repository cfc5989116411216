"""The `oebevseg` command line as a user types it."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from oebevseg_ros.cli import main
from tests.clitools import run_main

EXE = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")


def run(*args):
    return subprocess.run([EXE, *args], capture_output=True, text=True)


def test_help_lists_only_working_subcommands():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("synth", "check-dataset", "render-sample", "model-summary", "convert",
                "replay", "train", "eval", "eval-bag", "visualize", "demo", "record"):
        assert cmd in out.stdout


def test_bad_arguments_get_a_clear_error(tmp_path, capsys):
    def run(*args):
        return run_main(capsys, *args)

    for bad in (("--rate", "0"), ("--rate", "nan"), ("--scenes", "0"),
                ("--samples-per-scene", "1"), ("--image-size", "big")):
        out = run("demo", "--out", str(tmp_path / "d"), *bad)
        assert out.returncode == 2 and f"argument {bad[0]}" in out.stderr, bad
    out = run("demo", "--out", "")
    assert out.returncode == 2 and "--out is empty" in out.stderr
    out = run("demo", "--out", str(tmp_path / "d"), "--checkpoint", str(tmp_path / "no.pt"))
    assert out.returncode == 1 and "no.pt does not exist" in out.stderr
    assert not (tmp_path / "d").exists()
    mine = tmp_path / "mine"
    (mine / "bags").mkdir(parents=True)
    (mine / "thesis.tex").write_text("not the demo's")
    out = run("demo", "--out", str(mine))
    assert out.returncode == 1 and "thesis.tex" in out.stderr and "did not write" in out.stderr
    assert sorted(p.name for p in mine.iterdir()) == ["bags", "thesis.tex"]
    out = run("synth", "--out", str(tmp_path / "x"), "--scenes", "0")
    assert out.returncode == 2 and "argument --scenes: must be >= 1" in out.stderr
    out = run("synth", "--out", str(tmp_path / "x"), "--seed", "-1")
    assert out.returncode == 2 and "argument --seed" in out.stderr
    out = run("synth", "--out", str(tmp_path / "x"), "--image-size", "big")
    assert out.returncode == 2 and "1600x900" in out.stderr
    out = run("check-dataset", "--dataroot", str(tmp_path / "nowhere"))
    assert out.returncode == 2 and "does not exist" in out.stderr


def test_render_sample_refuses_paths_it_cannot_write(synth_root, tmp_path, capsys):
    for target, message in ((tmp_path, "must be a .png file name"),
                            (tmp_path / "x.jpg", "must be a .png file name"),
                            (Path("/proc/x.png"), "No such file or directory")):
        out = run_main(capsys, "render-sample", "--dataroot", synth_root, "--out", target)
        assert out.returncode == 2 and message in out.stderr, out.stderr
        assert "wrote" not in out.stdout and "Traceback" not in out.stderr


def test_check_and_render_on_the_synthetic_world(synth_root, tmp_path):
    out = run("check-dataset", "--dataroot", str(synth_root), "--samples", "1")
    assert out.returncode == 0, out.stderr
    assert "OK: every reference resolves" in out.stdout and "split val" in out.stdout
    png = tmp_path / "s.png"
    out = run("render-sample", "--dataroot", str(synth_root), "--out", str(png))
    assert out.returncode == 0, out.stderr
    img = cv2.imread(str(png))
    assert img.shape[0] > 100 and img.shape[1] > 2 * img.shape[0] and img.std() > 10


def test_model_summary_json_lists_every_table_ii_row():
    import json

    out = run("model-summary", "--preset", "cpu", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert [r["row"] for r in rows] == ["baseline", "normal", "normal+bev", "surround",
                                        "surround+bev", "surround+bev+pv"]
    assert set(rows[0]) == {"row", "ebc", "cioe_bev", "cioe_pv", "params", "norm_affine",
                            "comparable"}
    assert rows[0]["params"] < rows[1]["params"] < rows[3]["params"] < rows[5]["params"]


def test_json_outputs_need_a_file_path(capsys, tmp_path):
    for value in ("", ".", str(tmp_path)):
        for cmd in (["eval", "--checkpoint", "c.pt", "--dataroot", "d"],
                    ["eval-bag", "--checkpoint", "c.pt", "--bag", "b", "--out", "o"]):
            with pytest.raises(SystemExit) as e:
                main(cmd + ["--json", value])
            assert e.value.code == 2
            assert "--json: needs a file path" in capsys.readouterr().err


def test_a_full_disk_names_the_output_it_was_writing(tmp_path):
    """The OS reports ENOSPC without a path from deep inside a writer: the one line says
    which output and how much room is left; other errors pass through as they are."""
    import errno

    from oebevseg_ros.cli import _said

    full = OSError(errno.ENOSPC, "No space left on device")
    said = _said(full, tmp_path / "world" / "deeper")
    assert said.startswith(f"no space left on the device of {tmp_path / 'world' / 'deeper'} (")
    assert "MiB free) while writing it" in said
    named = OSError(errno.ENOSPC, "No space left on device", "x.mcap")
    assert _said(named, tmp_path) == str(named)  # it names its file already
    assert _said(ValueError("bad"), tmp_path) == "bad"
