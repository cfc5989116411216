"""One writer per output: a second command on a held output is refused in one line naming
the holder's pid; a lock whose process died is taken over; nothing is left behind."""

import os
import signal
import subprocess
import sys
import time

import pytest

from oebevseg_core.util.lock import OutputInUse, lock_path, output_lock

HOLD = """
import sys, time
from oebevseg_core.util.lock import output_lock
with output_lock(sys.argv[1], "oebevseg train"):
    print("held", flush=True)
    time.sleep(60)
"""


def holder(out):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_held_output_is_refused_naming_the_holder_then_taken_over_when_it_dies(tmp_path):
    out = tmp_path / "run"
    proc = holder(out)
    try:
        with pytest.raises(OutputInUse, match=f"run is in use by pid {proc.pid} "
                                              r"\(oebevseg train\)"):
            with output_lock(out, "oebevseg train"):
                pass
    finally:
        proc.send_signal(signal.SIGKILL)  # dies holding it: the file stays, the lock goes
        proc.wait()
    assert lock_path(out).exists()
    with output_lock(out, "oebevseg train") as path:
        assert path.read_text() == f"pid {os.getpid()} (oebevseg train)\n"
    assert not lock_path(out).exists()  # released and removed
    assert not out.exists()  # the lock never creates the output itself


def test_two_commands_on_one_output_the_second_is_refused_in_one_line(tmp_path):
    out = tmp_path / "world"
    proc = holder(out)
    try:
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, "-m", "oebevseg_ros.cli", "synth", "--out",
                              str(out), "--scenes", "1", "--quiet"], capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 2 and time.monotonic() - t0 < 30
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and f"in use by pid {proc.pid}" in lines[0], res.stderr
        assert not out.exists()
    finally:
        proc.kill()
        proc.wait()


def test_each_writing_command_holds_its_output(monkeypatch):
    from pathlib import Path

    from oebevseg_ros.cli import build_parser

    parse = build_parser().parse_args
    for argv in (["synth", "--out", "w"], ["convert", "--dataroot", "d", "--out", "w"],
                 ["eval-bag", "--checkpoint", "c", "--bag", "b", "--out", "w"],
                 ["record", "/x", "--out", "w"], ["demo", "--out", "w"],
                 ["train", "--dataroot", "d", "--out", "w"],
                 ["visualize", "--checkpoint", "c", "--dataroot", "d", "--out", "w"]):
        args = parse(argv)
        assert args.writes(args) == "w", argv
    args = parse(["train", "--resume", "runs/a/last.pt"])
    assert args.writes(args) == Path("runs/a")  # a resumed run holds its own directory
    monkeypatch.setenv("RANK", "3")  # torchrun: only the first process writes the run
    assert args.writes(args) is None
    for argv in (["eval", "--checkpoint", "c", "--dataroot", "d"], ["replay", "b"]):
        args = parse(argv)
        assert args.writes is None, argv


def test_an_output_where_nothing_can_be_written_is_named_as_such(tmp_path, capsys):
    """The lock is the first file a command writes: its failure says which directory cannot
    be written, not the hidden lock file's name."""
    from oebevseg_core.util.lock import OutputNotWritable
    from oebevseg_ros.cli import main

    with pytest.raises(OutputNotWritable, match=r"cannot write to /proc \(.*\), where x would "
                                                r"go"):
        with output_lock("/proc/x", "test"):
            pass
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root writes anyway: /proc shows the CLI's line instead
            ro = "/proc"
        assert main(["convert", "--dataroot", str(tmp_path), "--out", f"{ro}/bags"]) == 2
    finally:
        (tmp_path / "ro").chmod(0o700)
    err = capsys.readouterr().err
    assert f"oebevseg convert: error: cannot write to {ro} (" in err and ".lock" not in err, err
