"""The model in a child process gives what it gives in this one, and survives its child."""

import os
import signal
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from live_runtime.model_process import ModelPool, ModelProcess, ModelProcessError
from oebevseg_core.engine.batch import predict_prepared, warm_up
from oebevseg_core.engine.checkpoint import load_checkpoint, save_checkpoint
from oebevseg_core.models import preset
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.preprocess import prepare_frame


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("mp") / "tiny.pt"
    return save_checkpoint(path, OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))))


@pytest.fixture(scope="module")
def frames(checkpoint, nusc, synth_root):
    from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset

    model, _ = load_checkpoint(checkpoint)
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc)
    return [prepare_frame(ds[i].frame, model.cfg) for i in range(2)]


def test_predictions_equal_the_in_process_ones(checkpoint, frames):
    """The child sends the configs too, so that the node's process needs no copy of the
    network to build its pipeline."""
    model, _ = load_checkpoint(checkpoint)
    model.eval()
    torch.set_num_threads(1)
    want = predict_prepared(model, frames, [1, 2])
    mp = ModelProcess(checkpoint, threads=1)
    try:
        assert mp.model_config == model.cfg  # the sweep counts included
        got = mp.predict(frames, [1, 2])
        assert mp.threads == 1 and mp.last_model_s > 0 and mp.warm_up_s > 0
    finally:
        mp.close()
    for g, w in zip(got, want):
        assert g.stamp_ns == w.stamp_ns
        np.testing.assert_allclose(g.vehicle_prob, w.vehicle_prob, atol=1e-6)
        np.testing.assert_allclose(g.center, w.center, atol=1e-6)
        np.testing.assert_allclose(g.offset, w.offset, atol=1e-6)


@pytest.mark.parametrize("modality", ["c", "cr", "cl"])
def test_warm_up_runs_each_modality_and_changes_no_answer(modality, nusc, synth_root):
    """The start-up forward on a blank frame of the synthetic rig leaves the model as it was."""
    from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset

    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality=modality, image_hw=(64, 112))).eval()
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc)
    frame = [prepare_frame(ds[0].frame, model.cfg)]
    before = predict_prepared(model, frame, [1])[0]
    assert warm_up(model) > 0
    after = predict_prepared(model, frame, [1])[0]
    np.testing.assert_array_equal(after.vehicle_prob, before.vehicle_prob)
    np.testing.assert_array_equal(after.offset, before.offset)


def test_without_room_for_shared_memory_frames_go_through_the_pipe(checkpoint, frames,
                                                                   monkeypatch):
    """A container's small /dev/shm: one warning, then the old way, and the same answers."""
    from live_runtime import shared_arrays

    model, _ = load_checkpoint(checkpoint)
    model.eval()
    torch.set_num_threads(1)
    want = predict_prepared(model, frames, [1, 2])
    monkeypatch.setattr(shared_arrays, "_free_bytes", lambda path=None: 1 << 20)
    mp = ModelProcess(checkpoint, threads=1)
    try:
        with pytest.warns(RuntimeWarning, match="MiB free.*through the pipe"):
            got = mp.predict(frames, [1, 2])
        assert not mp.shared_memory and mp._block.name is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # said once: a second warning would raise here
            again = mp.predict(frames, [1, 2])
    finally:
        mp.close()
    for g, a, w in zip(got, again, want):
        np.testing.assert_allclose(g.vehicle_prob, w.vehicle_prob, atol=1e-6)
        np.testing.assert_allclose(a.vehicle_prob, w.vehicle_prob, atol=1e-6)

def test_a_child_that_dies_mid_frame_is_an_error_and_the_next_frame_starts_another(
        checkpoint, frames):
    import threading

    mp = ModelProcess(checkpoint, threads=1)
    try:
        first = mp.pid
        errors = []

        def run():
            try:
                mp.predict(frames, [1, 2])
            except ModelProcessError as e:
                errors.append(str(e))

        for _ in range(5):  # kill it while it runs the frame (a forward takes ~0.1 s here)
            t = threading.Thread(target=run)
            t.start()
            time.sleep(0.03)
            if t.is_alive():
                os.kill(first, signal.SIGKILL)
            t.join(30)
            if errors:
                break
        assert errors and "died" in errors[0], errors
        pred = mp.predict(frames[:1], [5])[0]
        assert mp.restarts == 1 and mp.pid != first and pred.stamp_ns == 5
        # A child found dead before a frame is sent is replaced too, counted.
        os.kill(mp.pid, signal.SIGKILL)
        time.sleep(0.3)
        assert mp.predict(frames[:1], [6])[0].stamp_ns == 6 and mp.restarts == 2
    finally:
        pid = mp.pid
        mp.close()
    assert not Path(f"/proc/{pid}").exists()


def test_a_bad_checkpoint_fails_at_start_naming_it(tmp_path):
    bad = tmp_path / "foreign.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelProcessError, match="foreign.pt"):
        ModelProcess(bad)


def test_a_pipeline_given_only_a_model_config_needs_a_predictor(checkpoint):
    from live_runtime.pipeline import LiveConfig, LivePipeline, LiveTopics

    model, _ = load_checkpoint(checkpoint)
    with pytest.raises(ValueError, match="needs a predictor"):
        LivePipeline(model.cfg, None, LiveTopics(images={}, infos={}), LiveConfig(reference="x"))


def test_a_pool_runs_frames_side_by_side_and_gives_the_same_predictions(checkpoint, frames):
    """Two threads calling one pool of two processes run at once (each on its own process),
    and each gets what the model gives in this process."""
    import threading

    from live_runtime.model_process import ModelPool

    model, _ = load_checkpoint(checkpoint)
    model.eval()
    want = predict_prepared(model, frames, [1, 2])
    pool = ModelPool(checkpoint, threads=1, workers=2)
    got, used = {}, set()
    try:
        assert len(set(pool.pids)) == 2 and pool.threads == 1
        assert pool.describe().startswith("2 processes (pid ")

        def run(i):
            got[i] = pool.predict([frames[i]], [i + 1])[0]

        threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):  # both busy at some moment: none free
            if pool._free.empty():
                used.add("both")
            time.sleep(0.001)
        pids = pool.pids
    finally:
        pool.close()
    assert used == {"both"}
    for i, w in enumerate(want):
        assert got[i].stamp_ns == w.stamp_ns
        np.testing.assert_allclose(got[i].vehicle_prob, w.vehicle_prob, atol=1e-6)
    assert not [p for p in pids if Path(f"/proc/{p}").exists()]


def test_a_pool_that_cannot_start_one_process_leaves_none(tmp_path):
    import multiprocessing

    from live_runtime.model_process import ModelPool

    bad = tmp_path / "foreign.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelProcessError, match="foreign.pt"):
        ModelPool(bad, workers=2)
    assert not [p for p in multiprocessing.active_children() if p.name == "oebevseg-model"]
    with pytest.raises(ValueError, match="workers"):
        ModelPool(bad, workers=0)


@pytest.mark.timeout(90)  # a watchdog that never fires fails here instead of hanging
def test_a_hung_child_is_killed_after_the_reply_timeout_and_replaced(checkpoint, frames):
    """SIGSTOP: the frame's reply never comes. The call gives up after the timeout, naming
    it, the stopped child is killed (not left behind) and the next frame runs on a new one."""
    # 5 s: the replacement's first frame must answer within it on a loaded 2-core host too.
    mp = ModelProcess(checkpoint, threads=1, reply_timeout_s=5.0)
    try:
        first = mp.pid
        os.kill(first, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(ModelProcessError, match=rf"\(pid {first}\) did not answer in 5.0 s"):
            mp.predict(frames[:1], [1])
        assert 5.0 <= time.monotonic() - t0 < 15.0 and mp.timeouts == 1
        time.sleep(0.2)
        assert not Path(f"/proc/{first}").exists() or \
            Path(f"/proc/{first}/stat").read_text().split()[2] == "Z"
        assert mp.predict(frames[:1], [2])[0].stamp_ns == 2 and mp.restarts == 1
    finally:
        mp.close()


@pytest.mark.timeout(120)
def test_a_dead_child_is_seen_before_a_frame_needs_it_and_revived(checkpoint):
    """SIGKILL while nothing asks for a frame (a managed node inactive): ``dead`` says so at
    once (the node's diagnostics timer asks), and ``revive`` (the node's activate) starts a
    new one. The reply timeout stays within 30 s of the warm-up however slow that was."""
    pool = ModelPool(checkpoint, threads=1, workers=2)
    try:
        first = pool.pids[0]
        os.kill(first, signal.SIGKILL)
        t0 = time.monotonic()
        while not pool.dead() and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert pool.dead() == [f"pid {first}, exit code -9"]
        assert f"dead: pid {first}, exit code -9 (replaced at the next frame)" in \
            pool.describe()
        assert pool.revive() == 1 and pool.restarts == 1 and not pool.dead()
        assert first not in pool.pids and all(pool.pids)
        one = pool.processes[1]
        for warm, timeout in ((0.1, 5.0), (0.5, 10.0), (4.25, 34.25), (40.0, 70.0)):
            one.warm_up_s = warm
            assert one.reply_timeout_s == pytest.approx(timeout), warm
    finally:
        pool.close()
