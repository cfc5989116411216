"""`--force` only ever replaces what this project wrote."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import MARKER, generate
from oebevseg_core.util.safety import RefusedPath, check_output_path
from tests.helpers.files import intact, precious

CLI = [sys.executable, "-m", "oebevseg_ros.cli"]
ROOT = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("out", ["", ".", "..", "~", "/"])
def test_synth_force_refuses_the_working_directory_its_parents_home_and_root(tmp_path, out):
    cwd = precious(tmp_path / "work" / "here")
    res = subprocess.run(CLI + ["synth", "--out", out, "--force", "--scenes", "1",
                                "--samples-per-scene", "2"], cwd=cwd, capture_output=True,
                         text=True, env={"HOME": str(cwd), "PATH": "/usr/bin:/bin",
                                         "PYTHONPATH": str(ROOT)})
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "--out" in res.stderr, res.stderr
    assert intact(cwd)


def test_synth_force_refuses_a_directory_it_did_not_write(tmp_path):
    mine = precious(tmp_path / "mine")
    res = subprocess.run(CLI + ["synth", "--out", str(mine), "--force", "--scenes", "1",
                                "--samples-per-scene", "2"], capture_output=True, text=True)
    assert res.returncode == 2 and "not a synthetic world" in res.stderr, res.stderr
    assert intact(mine)
    plain = subprocess.run(CLI + ["synth", "--out", str(mine)], capture_output=True, text=True)
    assert plain.returncode == 2 and "pass --force" in plain.stderr
    afile = tmp_path / "a_file"
    afile.write_text("x")
    res = subprocess.run(CLI + ["synth", "--out", str(afile), "--force"], capture_output=True,
                         text=True)
    assert res.returncode == 2 and "not a directory" in res.stderr and "Traceback" not in \
        res.stderr
    assert afile.read_text() == "x"


def test_synth_force_replaces_its_own_world(tmp_path):
    cfg = SynthConfig(scenes=1, samples_per_scene=2, image_width=160, image_height=96,
                      workers=1)
    out = generate(cfg, tmp_path / "w", progress=False)
    (out / "stale.txt").write_text("from the old world")
    generate(cfg, out, force=True, progress=False)
    assert (out / MARKER).is_file() and not (out / "stale.txt").exists()


def test_check_output_path_names_the_reason(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RefusedPath, match="empty"):
        check_output_path("")
    with pytest.raises(RefusedPath, match="current directory"):
        check_output_path(".")
    assert check_output_path("new") == tmp_path / "new"
