"""`oebevseg train`: a step changes every parameter, a short run learns, a killed run resumes
to the same losses, DDP ranks agree with one process, bad checkpoints are named."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from oebevseg_core.engine.batch import predict, run_batch, to_device
from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.runlog import read_log
from oebevseg_core.engine.trainer import Trainer, one_cycle
from tests.clitools import run_main
from tests.core.engine.conftest import MODEL_ARGS, SMALL_MODEL, WORLD

CLI = [sys.executable, "-m", "oebevseg_ros.cli"]


def losses(run_dir, key="total"):
    return {r["step"]: r[key] for r in read_log(run_dir / "log.jsonl", "train")}


def test_one_step_changes_the_loss_and_every_parameter(train_cfg, tmp_path):
    from oebevseg_core.engine.data import BevTrainingData, open_split
    from oebevseg_core.preprocess import collate

    cfg = replace(train_cfg, steps=1)
    t = Trainer(SMALL_MODEL, cfg, tmp_path, device="cpu", progress=False, tensorboard=False)
    data = BevTrainingData(open_split(cfg, SMALL_MODEL, "train"), SMALL_MODEL, cfg,
                           augment=False)
    batch = to_device(collate([data[0]]), torch.device("cpu"))

    def loss_now() -> float:
        with torch.no_grad():
            return run_batch(t.trainable.net.eval(), batch, t.trainable.loss).losses["total"]

    before_loss = loss_now()
    before = {n: p.detach().clone() for n, p in t.trainable.named_parameters()}
    t.fit()
    unchanged = [n for n, p in t.trainable.named_parameters() if torch.equal(p, before[n])]
    assert unchanged == [], f"parameters a step left unchanged: {unchanged[:8]}"
    assert loss_now() != before_loss
    _, extra = load_checkpoint(tmp_path / "last.pt")
    assert extra["step"] == 1 and extra["train_config"]["steps"] == 1
    assert set(extra) >= {"optimizer", "scheduler", "rng", "loss_state", "progress"}


def test_a_short_run_lowers_the_loss(train_cfg, tmp_path):
    cfg = replace(train_cfg, steps=24, lr=3e-3, batch_size=2, log_every=1)
    Trainer(SMALL_MODEL, cfg, tmp_path, device="cpu", progress=False, tensorboard=False).fit()
    ce = losses(tmp_path, "ce")
    first, last = np.mean([ce[s] for s in range(1, 5)]), np.mean([ce[s] for s in range(21, 25)])
    assert last < 0.8 * first, (first, last)
    val = read_log(tmp_path / "log.jsonl", "val")
    assert val and val[-1]["frames"] == 4 and 0 <= val[-1]["iou_unfiltered"] <= 1
    assert (tmp_path / "best.pt").is_file()
    best, extra = load_checkpoint(tmp_path / "best.pt")
    assert "optimizer" not in extra and extra["val"]["iou_unfiltered"] == val[-1]["iou_unfiltered"]


def test_one_cycle_schedule_warms_up_then_anneals_and_never_goes_negative():
    f = one_cycle(4, 0.05)  # torch's OneCycleLR gives a negative rate here
    values = [f(s) for s in range(5)]
    assert values[0] == pytest.approx(1 / 25) and values[1] == 1.0
    assert all(v > 0 for v in values) and values[4] == pytest.approx(1 / 25e4)
    g = one_cycle(1000, 0.05)
    assert g(25) == pytest.approx(1 / 25 + (1 - 1 / 25) / 2) and g(50) == 1.0
    assert g(525) == pytest.approx(1 + (1 / 25e4 - 1) / 2)
    c = one_cycle(1000, 0.05, anneal=False)  # --schedule constant: the same warm-up, no decay
    assert [c(s) for s in (0, 25, 50, 999)] == [g(0), g(25), 1.0, 1.0]


def test_schedule_is_checked_and_reaches_the_optimizer(train_cfg, tmp_path):
    with pytest.raises(ValueError, match="schedule must be one of"):
        replace(train_cfg, schedule="cosine")
    for schedule, end in (("onecycle", 1 / 25e4), ("constant", 1.0)):
        t = Trainer(SMALL_MODEL, replace(train_cfg, steps=40, schedule=schedule),
                    tmp_path / schedule, device="cpu", progress=False, tensorboard=False)
        assert t.scheduler.lr_lambdas[0](40) == pytest.approx(end)
        assert t.optimizer.param_groups[0]["lr"] == pytest.approx(train_cfg.lr / 25)


def _train_cli(train_cfg, out, steps, extra=()):
    return CLI + ["train", *MODEL_ARGS, "--dataroot", train_cfg.dataroot, "--version",
                  train_cfg.version, "--steps", str(steps), "--batch-size", "1",
                  "--accumulate", "1", "--workers", "0", "--val-every", "0", "--log-every", "1",
                  "--lr", "1e-3", "--quiet", "--out", str(out), *extra]


def _wait_for_step(run_dir, step, proc, timeout=120):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (run_dir / "log.jsonl").is_file() and max(losses(run_dir), default=0) >= step:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"no step {step} within {timeout} s")


KILLED_RUN_STEPS = 8


@pytest.fixture(scope="module")
def uninterrupted_losses(train_world, tmp_path_factory) -> dict:
    """Each step's loss of a run of KILLED_RUN_STEPS that nothing stops, once for both ways
    of stopping one."""
    cfg = replace(TrainConfig(), dataroot=str(train_world), version=WORLD.version)
    ref = tmp_path_factory.mktemp("uninterrupted")
    subprocess.run(_train_cli(cfg, ref, KILLED_RUN_STEPS), check=True, capture_output=True)
    return losses(ref)


def _killed_at(train_cfg, run, step, how, extra) -> tuple[int, Path]:
    """Start (or resume) the run, stop it with ``how`` once its log reaches ``step``, check
    how it ended; (the step its last.pt holds, a stale partial left as a cut write leaves
    one)."""
    proc = subprocess.Popen(_train_cli(train_cfg, run, KILLED_RUN_STEPS,
                                       ["--checkpoint-every", "2", *extra]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_step(run, step, proc)
    proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=120)
    if how == "SIGTERM":  # stops after the current step with a checkpoint and one line
        assert proc.returncode == 128 + signal.SIGTERM, err
        assert "stopped by SIGTERM" in err and "Traceback" not in err
        assert not list(run.glob("*.partial"))
    else:
        assert proc.returncode == -signal.SIGKILL
    _, saved = load_checkpoint(run / "last.pt")  # whole, whatever the kill interrupted
    stale = run / f".last.pt.{proc.pid}.k1ll3d.partial"  # a write the kill cut short
    stale.touch()
    return saved["step"], stale


def test_killed_runs_resume_to_the_uninterrupted_losses(train_cfg, uninterrupted_losses,
                                                        tmp_path):
    """SIGTERM at step 3, resumed; that run SIGKILLed two steps later, resumed to the end:
    the losses after each resume are the uninterrupted run's, and each start removes the
    partial writes of processes that are gone."""
    steps, want = KILLED_RUN_STEPS, uninterrupted_losses
    run = tmp_path / "run"
    resume = ["--resume", str(run / "last.pt")]
    term, stale = _killed_at(train_cfg, run, 3, "SIGTERM", [])
    assert 3 <= term < steps
    kill, stale2 = _killed_at(train_cfg, run, term + 2, "SIGKILL", resume)
    assert not stale.exists()  # its process was gone: removed when the resumed run started
    assert term <= kill < steps
    logged = losses(run)
    for s in range(term + 1, term + 3):  # what the SIGKILLed run logged before its end
        assert logged[s] == pytest.approx(want[s], rel=1e-5, abs=1e-6), (s, logged[s], want[s])
    res = subprocess.run(_train_cli(train_cfg, run, steps, resume), capture_output=True,
                         text=True)
    assert res.returncode == 0, res.stderr
    assert not stale2.exists() and not list(run.glob("*.partial"))
    got = losses(run)  # later lines for a step win: the resumed run's
    for s in range(kill + 1, steps + 1):
        assert got[s] == pytest.approx(want[s], rel=1e-5, abs=1e-6), (s, got[s], want[s])


def test_ddp_two_ranks_equal_one_process_with_the_same_global_batch(train_cfg, tmp_path):
    # One thread in both: the backward's float sums depend on the thread count (at this
    # initialisation a few per cent on some gradients), and torchrun gives each rank one.
    # The mean is clipped: the released recipe clips the sum over accumulated forwards, which
    # depends on how the global batch is split into forwards (2 here, 1 per rank there).
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    clip = ["--grad-clip-of", "mean"]
    single = tmp_path / "single"
    subprocess.run(_train_cli(train_cfg, single, 3, ["--accumulate", "2", *clip]), check=True,
                   capture_output=True, env=env)
    ddp = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           "--master_port", str(29500 + os.getpid() % 1000), "-m", "oebevseg_ros.cli",
           *_train_cli(train_cfg, ddp, 3, clip)[3:]]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    sync = read_log(ddp / "log.jsonl", "ddp")
    assert sync and sync[-1]["world"] == 2
    a, b = sync[-1]["param_checksums"]
    assert a == b  # identical parameters on both ranks
    m1, _ = load_checkpoint(single / "last.pt")
    m2, _ = load_checkpoint(ddp / "last.pt")
    for (name, p1), (_, p2) in zip(m1.named_parameters(), m2.named_parameters()):
        torch.testing.assert_close(p1, p2, rtol=1e-4, atol=1e-5, msg=name)
    s, d = losses(single), losses(ddp)
    for k in (1, 2, 3):
        assert d[k] == pytest.approx(s[k], rel=1e-4)


def test_bad_checkpoints_give_one_clear_line(train_cfg, trained_run, tmp_path, capsys):
    run = shutil.copytree(trained_run, tmp_path / "run")  # 3 steps; resumed below
    last = run / "last.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {"w": torch.zeros(1)}}, foreign)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    cases = [
        (["--resume", str(truncated)], "truncated.pt cannot be read"),
        (["--resume", str(truncated)], "a zip archive of"),
        (["--resume", str(text)], "notes.pt cannot be read (not a complete checkpoint written "
                                  "by this project): 17 bytes of text, not a zip archive"),
        (["--resume", str(foreign)], "foreign.pt has no model_config"),
        (["--resume", str(tmp_path / "missing.pt")], "missing.pt does not exist"),
        (["--resume", str(last), "--lr", "2e-3"], "cannot change: --lr (the run has 0.001)"),
        (["--resume", str(run / "best.pt")], "holds no training state"),
    ]
    for extra, message in cases:
        res = run_main(capsys, *_train_cli(train_cfg, tmp_path / "again", 4, extra)[3:])
        assert res.returncode == 2, (extra, res.stderr)
        assert message in res.stderr and "Traceback" not in res.stderr, res.stderr
    other = run_main(capsys, *_train_cli(train_cfg, tmp_path / "again", 4,
                                         ["--resume", str(last), "--modality", "c"])[3:])
    assert other.returncode == 2 and "model modality (the run has 'cl')" in other.stderr
    # --resume alone continues the run where it is, with the configs it carries; more steps
    # extend it.
    more = run_main(capsys, "train", "--resume", str(last), "--steps", "4", "--quiet")
    assert more.returncode == 0, more.stderr
    assert "trained 4 steps" in more.stdout and str(run) in more.stdout
    assert max(losses(run)) == 4
    # Evaluation names the foreign file too.
    res = run_main(capsys, "eval", "--checkpoint", foreign, "--dataroot", train_cfg.dataroot,
                   "--version", train_cfg.version)
    assert res.returncode == 2 and "foreign.pt has no model_config" in res.stderr


def test_a_missing_dataroot_is_one_line_and_leaves_nothing_in_out(train_cfg, tmp_path, capsys):
    argv = _train_cli(train_cfg, tmp_path / "run", 2)[3:]
    argv[argv.index("--dataroot") + 1] = str(tmp_path / "typo")
    for _ in range(2):  # the retry is refused for the same reason, not for a half-made run
        res = run_main(capsys, *argv)
        assert res.returncode == 2 and "typo does not exist" in res.stderr, res.stderr
        assert "Traceback" not in res.stderr
        assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_a_checkpoint_from_before_a_field_existed_resumes_with_its_default(trained_run):
    """Checkpoints written before ``schedule`` existed ran the one-cycle schedule."""
    from oebevseg_core.engine.config import TrainConfig
    from oebevseg_core.engine.trainer import check_resume

    path = trained_run / "last.pt"
    net, payload = load_checkpoint(path)
    payload["model_config_dict"] = net.cfg.to_dict()
    cfg = TrainConfig.from_dict(payload["train_config"])
    del payload["train_config"]["schedule"]
    check_resume(path, payload, net.cfg, cfg)  # no error: the default is what it ran
    with pytest.raises(CheckpointError, match="train schedule: 'onecycle' != 'constant'"):
        check_resume(path, payload, net.cfg, replace(cfg, schedule="constant"))


def test_the_trainer_itself_refuses_a_resume_under_another_model_config(trained_run,
                                                                       tmp_path):
    """The CLI refuses first; a Python caller reaches the Trainer's own check, which names
    the field."""
    last = trained_run / "last.pt"
    _, payload = load_checkpoint(last)
    cfg = TrainConfig.from_dict(payload["train_config"])
    other = replace(SMALL_MODEL, lidar_sweeps=SMALL_MODEL.lidar_sweeps + 2)
    with pytest.raises(CheckpointError, match="trained with another config: model "
                                              "lidar_sweeps"):
        Trainer(other, cfg, tmp_path / "run", device="cpu", resume=last, progress=False,
                tensorboard=False)


def test_predict_is_run_batch_on_prepared_frames(train_cfg, tmp_path):
    from oebevseg_core.engine.data import BevTrainingData, open_split
    from oebevseg_core.preprocess import collate

    torch.manual_seed(0)
    t = Trainer(SMALL_MODEL, train_cfg, tmp_path, device="cpu", progress=False,
                tensorboard=False)
    net = t.trainable.net.eval()
    data = BevTrainingData(open_split(train_cfg, SMALL_MODEL, "val"), SMALL_MODEL, train_cfg,
                           augment=False)
    frames = [data.sample(i).frame for i in range(2)]
    preds = predict(net, frames)
    with torch.no_grad():
        out = run_batch(net, to_device(collate([data[0], data[1]]), torch.device("cpu")))
    for i, p in enumerate(preds):
        np.testing.assert_allclose(p.vehicle_prob, torch.sigmoid(out.outputs["seg"][i, 0]),
                                   rtol=1e-5, atol=1e-6)
        assert p.stamp_ns == frames[i].stamp_ns and p.offset.shape == (2, 48, 48)
    with pytest.raises(ValueError, match="eval"):
        predict(net.train(), frames)
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "none.pt")


def test_a_world_without_validation_keyframes_trains_and_says_so_once(tmp_path, capsys):
    """One scene, all of it in train: the run validates nothing, says so once, and writes
    its last.pt (it used to end in a StopIteration traceback after its last step)."""
    from oebevseg_core.engine.config import TrainConfig
    from oebevseg_core.synth.generate import generate
    from tests.core.engine.conftest import WORLD

    world = generate(replace(WORLD, scenes=1, samples_per_scene=2, val_fraction=0.0),
                     tmp_path / "one", progress=False)
    cfg = replace(TrainConfig(), dataroot=str(world), version=WORLD.version, steps=2,
                  batch_size=1, accumulate=1, workers=0, val_every=1, log_every=1, lr=1e-3)
    st = Trainer(SMALL_MODEL, cfg, tmp_path / "run", device="cpu", progress=False).fit()
    assert st.step == 2 and (tmp_path / "run" / "last.pt").is_file()
    assert not (tmp_path / "run" / "best.pt").exists()
    err = capsys.readouterr().err
    assert err.count("nothing to validate") == 1, err


def test_train_starts_the_encoder_from_a_weights_file(train_cfg, tmp_path):
    from tests.helpers.models import timm_state_dict

    sd = timm_state_dict(SMALL_MODEL)
    weights = tmp_path / "ese_vovnet99b.pth"
    torch.save(sd, weights)
    run = tmp_path / "run"
    res = subprocess.run(_train_cli(train_cfg, run, 1, ["--encoder-weights", str(weights),
                                                        "--lr", "1e-12"]),
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"encoder weights from {weights}: timm ese_vovnet99b layout" in res.stderr
    (line,) = read_log(run / "log.jsonl", "encoder_weights")
    assert line["layout"] == "timm" and line["loaded"] > 400 and line["random_ese"] > 0
    model, extra = load_checkpoint(run / "last.pt")
    assert extra["train_config"]["encoder_weights"] == str(weights)
    got = model.encoder.state_dict()  # one step at lr 1e-12 leaves the weights where they were
    for key, ours in (("stem.0.conv.weight", "stem.0.0.weight"),
                      ("stages.2.blocks.8.conv_concat.conv.weight",
                       "stages.2.blocks.8.concat.0.weight")):
        torch.testing.assert_close(got[ours], sd[key], rtol=0, atol=1e-6)
    # A file that does not fit: one line, exit 2, nothing written into --out.
    torch.save({k: v for k, v in sd.items() if not k.startswith("stages.1.")}, weights)
    bad = tmp_path / "bad"
    res = subprocess.run(_train_cli(train_cfg, bad, 1, ["--encoder-weights", str(weights)]),
                         capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "backbone tensors" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (bad / "log.jsonl").exists() and not (bad / "last.pt").exists()
