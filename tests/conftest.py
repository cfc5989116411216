"""Shared fixtures: one small synthetic nuScenes world per test session."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from tests.helpers.once import made_once
from tests.lookup_fixture import lookup  # noqa: F401 - a fixture for every package's tests

# The workers of a parallel run (pytest-xdist, `-n`) share the cores: each worker, and every
# process it starts, gets its share of OpenMP threads, so that no thread spins waiting for a
# core another worker holds. An OMP_NUM_THREADS of the user's own is kept.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    os.environ.setdefault("OMP_NUM_THREADS", str(max(
        1, len(os.sched_getaffinity(0)) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))))
    if "torch" in sys.modules:  # imported before this file: tell it too
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

# The modules that take longest (a minute or more of a worker's time), longest first. A
# parallel run hands each worker a whole module at a time: started first, these leave the short
# modules to fill the end, so that no worker waits long on another's last module.
LONG_MODULES = ("tests/ros/test_bev_node.py", "tests/core/engine/test_training.py",
                "tests/test_bench_scripts.py", "tests/core/deploy/test_export.py",
                "tests/core/models/test_models.py", "tests/live_runtime/test_model_process.py",
                "tests/ros/test_replay.py", "tests/ros/test_load.py", "tests/ros/test_demo.py")


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker more than the cores (setup.cfg caps it at four). A worker spends
    about a fifth of its time waiting (on a child's start-up, DDS discovery, a node's reply, a
    deadline), which on two cores left about 0.4 of a core idle through the run; a third worker
    fills it."""
    return len(os.sched_getaffinity(0)) + 1


def pytest_collection_modifyitems(config, items):
    if os.environ.get("PYTEST_XDIST_WORKER"):  # a worker: every worker sorts alike
        rank = {m: i for i, m in enumerate(LONG_MODULES)}
        items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


SMALL = SynthConfig(scenes=2, samples_per_scene=3, seed=3, image_width=480, image_height=270,
                    write_masks=True, val_fraction=0.5, workers=1)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A 2-scene x 3-keyframe world at 480x270 with instance masks (about 10 s)."""
    made = made_once(tmp_path_factory, "synth",
                     lambda out: generate(SMALL, out / "nuscenes", progress=False))
    return made / "nuscenes"


@pytest.fixture(scope="session")
def sweeps_bag(tmp_path_factory) -> Path:
    """One scene of five keyframes (2.5 s: looped, it jumps back in time) with nuScenes'
    camera sweeps (12 Hz), converted: a set is complete, and handed out, the moment its last
    camera arrives, about 20 a second."""
    from bags.convert import convert

    def make(root: Path) -> None:
        world = generate(SynthConfig(scenes=1, samples_per_scene=5, seed=7, image_width=320,
                                     image_height=180, camera_hz=12.0, workers=1),
                         root / "ns", progress=False)
        convert(world, "v1.0-mini", root / "bags", workers=1, progress=False)

    return made_once(tmp_path_factory, "sweeps", make) / "bags" / "scene-0001"


@pytest.fixture(scope="session")
def nusc(synth_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=SMALL.version, dataroot=str(synth_root), verbose=False)


@pytest.fixture(scope="session")
def bags_dir(synth_root, tmp_path_factory):
    """The session world converted to bags (one per scene, with rig YAMLs)."""
    from bags.convert import convert

    return made_once(tmp_path_factory, "bags", lambda out: convert(
        synth_root, "v1.0-mini", out, workers=1, progress=False))


def require_cpu_kernels() -> None:
    """Skip only where no C++ compiler exists (the pure-PyTorch paths are then the product);
    where one does, kernels that did not build are a failure, never a skip."""
    from oebevseg_core.ops import cpu_kernels

    try:
        cpu_kernels.find_compiler()
    except RuntimeError as e:
        pytest.skip(f"the CPU kernels cannot be built here: {e}")
    assert cpu_kernels.library() is not None, \
        "a C++ compiler is here, yet the CPU kernels did not build (see the warning above)"


@pytest.fixture
def cpu_kernels_built() -> None:
    require_cpu_kernels()
