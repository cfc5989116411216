"""Nothing untrusted is unpickled or evaluated: checkpoints load with weights_only=True,
YAML with the safe loader, no eval/exec/pickle anywhere in the project's code; sensor data
staged on disk or in shared memory is readable by its owner only."""

import ast
import os
import stat
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("oebevseg_core", "msg_adapters", "live_runtime", "bags", "oebevseg_ros", "bench")


def _calls():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Call):
                    f = node.func
                    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                    owner = getattr(f.value, "id", "") if isinstance(f, ast.Attribute) else ""
                    yield f"{path.relative_to(ROOT)}:{node.lineno}", owner, name, node


def test_no_unsafe_loading_anywhere():
    bad = []
    for where, owner, name, node in _calls():
        kw = {k.arg: k.value for k in node.keywords}
        if name in ("eval", "exec") and isinstance(node.func, ast.Name):
            bad.append(f"{where}: {name}()")
        elif owner in ("pickle", "dill", "marshal") and name in ("load", "loads"):
            bad.append(f"{where}: {owner}.{name}")
        elif owner == "yaml" and name in ("load", "unsafe_load", "full_load", "load_all"):
            bad.append(f"{where}: yaml.{name} (use yaml.safe_load)")
        elif owner == "torch" and name == "load" and not (
                isinstance(kw.get("weights_only"), ast.Constant)
                and kw["weights_only"].value is True):
            bad.append(f"{where}: torch.load without weights_only=True")
    assert not bad, bad


def test_staged_bags_and_shared_frames_are_the_owner_s_only(tmp_path):
    from bags.staged import StagedBag
    from live_runtime.shared_arrays import ArrayBlock

    bag = StagedBag(tmp_path / "out")
    try:
        assert stat.S_IMODE(bag.staging.stat().st_mode) == 0o700
    finally:
        bag.abandon()
    block = ArrayBlock()
    try:
        name, _ = block.write([{"images": np.zeros((2, 3), np.uint8)}])
        mode = stat.S_IMODE(os.stat(f"/dev/shm/{name}").st_mode)
        assert mode & 0o077 == 0, oct(mode)
    finally:
        block.close()


def test_package_urls_cannot_leave_their_package():
    """package:// names a file inside the package: a path that climbs out of it is refused
    before anything opens it (checked lexically: a symlink-install's links stay usable)."""
    from oebevseg_ros.package_files import resolve_package_url

    for bad in ("package://oebevseg_ros/../../../etc/passwd",
                "package://oebevseg_ros/models/../../../tmp/x.pt",
                "package://oebevseg_ros//etc/passwd", "package://other_pkg/../x.pt"):
        with pytest.raises(FileNotFoundError, match="leaves package .*'s directory"):
            resolve_package_url(bad)
    assert resolve_package_url("package://oebevseg_ros/models/../models/demo_cl.pt") \
        .endswith("models/demo_cl.pt")


def test_a_pickled_object_in_a_checkpoint_is_refused_as_unsafe(tmp_path):
    """torch.save of an object that runs code when unpickled: the weights-only load refuses
    it, and the message says why rather than calling the file damaged."""
    import torch

    from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint

    class Runs:
        def __reduce__(self):
            return (print, ("ran",))

    path = tmp_path / "evil.pt"
    torch.save({"model_config": {}, "state_dict": Runs()}, path)
    with pytest.raises(CheckpointError, match=r"holds a Python object \(GLOBAL .*print\) that "
                                              r"a weights-only load does not run: refused as "
                                              r"unsafe") as e:
        load_checkpoint(path)
    assert "damaged" not in str(e.value)
