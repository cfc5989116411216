"""Atomic writes: whole or nothing under the real name, with the permissions open() gives."""

import os
import stat

import pytest

from oebevseg_core.util.files import write_bytes_atomic


def test_an_atomic_file_gets_the_mode_a_plain_file_would(tmp_path):
    plain = tmp_path / "plain"
    plain.write_bytes(b"x")
    ours = write_bytes_atomic(tmp_path / "ours", b"x")
    mode = stat.S_IMODE(os.stat(ours).st_mode)
    assert mode == stat.S_IMODE(os.stat(plain).st_mode)
    assert mode & stat.S_IRGRP  # readable by others, unlike mkstemp's 0600


def test_a_failed_write_leaves_neither_file_nor_temporary(tmp_path):
    target = tmp_path / "t.json"
    target.write_text("old")

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        from oebevseg_core.util.files import atomic_output

        with atomic_output(target) as f:
            f.write(b"half")
            raise Boom
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.json"]


def test_partials_of_dead_processes_are_removed_and_live_ones_kept(tmp_path):
    import subprocess

    from oebevseg_core.util.files import remove_stale_partials

    dead = subprocess.Popen(["true"])
    dead.wait()
    gone = tmp_path / f".last.pt.{dead.pid}.abc123.partial"
    live = tmp_path / f".last.pt.{os.getpid()}.def456.partial"
    other = tmp_path / ".notes.txt.partial"  # not one of atomic_output's: left alone
    for p in (gone, live, other):
        p.touch()
    assert remove_stale_partials(tmp_path) == [gone]
    assert live.exists() and other.exists() and not gone.exists()
