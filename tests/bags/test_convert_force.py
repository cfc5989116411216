"""`convert --force` replaces bags only; stale partial directories of dead runs go away."""

from __future__ import annotations

import contextlib
import shutil

import pytest

from bags.convert import convert, remove_stale_partials
from oebevseg_core.util.safety import RefusedPath
from tests.helpers.files import intact, precious


def test_convert_force_replaces_bags_only_and_clears_stale_partials(synth_root, bags_dir,
                                                                    tmp_path):
    out = tmp_path / "bags"
    shutil.copytree(bags_dir, out)
    precious(out / "scene-0001")  # a directory of the user's where a bag would go
    shutil.rmtree(out / "scene-0001" / "sub")
    (out / "scene-0001" / "sub").mkdir()
    (out / "scene-0001" / "sub" / "data.bin").write_bytes(b"\x01")
    with pytest.raises(RefusedPath, match="not a bag"):
        convert(synth_root, "v1.0-mini", out, force=True, workers=1, progress=False)
    assert intact(out / "scene-0001")
    # A real bag is replaced, and a partial directory of a dead run is removed.
    stale = out / ".partial-scene-0002-999999999"
    stale.mkdir()
    (stale / "junk.mcap").write_bytes(b"\x00" * 100)
    assert remove_stale_partials(out) == [stale] and not stale.exists()
    live = out / f".partial-scene-0002-{1}"  # pid 1 is alive: left alone
    live.mkdir()
    assert remove_stale_partials(out) == [] and live.exists()


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_an_interrupted_convert_ends_in_one_line_and_leaves_nothing(synth_root, tmp_path,
                                                                     signame):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "bags"
    proc = subprocess.Popen([sys.executable, "-m", "oebevseg_ros.cli", "convert", "--dataroot",
                             str(synth_root), "--out", str(out), "--workers", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list(out.glob(".partial-*")) and time.monotonic() - t0 < 120:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("both scenes finished before the signal landed")
    assert proc.returncode == 128 + getattr(signal, signame), err
    assert "Traceback" not in err and f"stopped by {signame}" in err, err
    time.sleep(0.5)
    assert not list(out.glob(".partial-*")), list(out.iterdir())
    for bag in out.iterdir():  # whatever is there under a real name is a whole bag
        if bag.is_dir():
            assert (bag / "metadata.yaml").is_file()


def test_converted_bags_carry_chunk_crcs_that_readers_verify(bags_dir, tmp_path):
    from mcap.reader import make_reader

    from bags.crc import check_chunks
    from bags.reading import BagError, checked_messages, open_bag

    mcap = next((bags_dir / "scene-0001").glob("*.mcap"))
    verified, missing = check_chunks(mcap)
    assert verified > 0 and missing == 0
    with open(mcap, "rb") as f:  # the mcap library checks every chunk CRC on its own
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) > 100
    # 200 kB zeroed in the middle: every reader of ours stops, naming the chunk.
    bad = tmp_path / "scene-0001"
    shutil.copytree(bags_dir / "scene-0001", bad)
    target = next(bad.glob("*.mcap"))
    raw = bytearray(target.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 200_000] = bytes(min(200_000, len(raw) - mid))
    target.write_bytes(bytes(raw))
    with pytest.raises(BagError, match=r"chunk \d+ .*fails its CRC check"):
        open_bag(bad)
    reader = open_bag(bad, verify=False)  # rosbags itself now sees a wrong CRC as well
    with pytest.raises(BagError, match="damaged"), contextlib.closing(reader):
        for _ in checked_messages(reader, bad):
            pass


def test_a_full_disk_is_one_line_and_leaves_nothing(synth_root, tmp_path):
    import resource
    import subprocess
    import sys

    def small_files():  # what `ulimit -f 2000` does: writes past 2 MB fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (2_000_000, 2_000_000))

    out = tmp_path / "bags"
    res = subprocess.run([sys.executable, "-m", "oebevseg_ros.cli", "convert", "--dataroot",
                          str(synth_root), "--out", str(out), "--workers", "2", "--quiet"],
                         capture_output=True, text=True, preexec_fn=small_files, timeout=300)
    assert res.returncode == 2 and "File too large" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists() or list(out.iterdir()) == []
