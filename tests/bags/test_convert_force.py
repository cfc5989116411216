"""`convert --force` replaces bags only; stale partial directories of dead runs go away."""

from __future__ import annotations

import shutil

import pytest

from bags.convert import convert, remove_stale_partials
from oebevseg_core.safety import RefusedPath
from tests.core.test_force_safety import intact, precious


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
