"""The benchmark scripts run (small sizes on CPU) and print their figures. The end-to-end
runs are marked ``bench``: `make test-bench` runs them, `make test` leaves them out (they are
about a fifth of the suite's time); the refusals and the IoU-threshold check run in both."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.bench
def test_gpu_check_runs_on_cpu_with_small_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "gpu_check.py"), "--small"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("forward latency tiny", "float32", "bfloat16", "training step batch 1",
                   "selective_scan d=64"):
        assert needle in out.stdout, out.stdout


@pytest.mark.bench
def test_model_benchmark_runs_at_small_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_model.py"), "--small"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("fused over the loop", "chunked over the loop", "state kept in float32",
                   "surround+bev+pv",
                   "full model, modality cr", "of its baseline", "= EBC + CIOE",
                   "bf16 autocast"):
        assert needle in out.stdout, out.stdout


@pytest.mark.bench
def test_training_stage_benchmark_runs_at_small_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_train_stages.py"),
                          "--presets", "tiny", "--rounds", "1", "--steps", "1",
                          "--image-size", "112x64", "--malloc", "both", "--warmup", "1",
                          "--bev-resolution", "1.5625"],  # 64 x 64 cells
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("tiny preset, malloc kept", "tiny preset, malloc system", "encoder", "ebc",
                   "pv_enhance", "other (between)", "optimizer", "full / baseline", "peak RSS",
                   "page faults / step", "system CPU s / step", "x 1 steps", "host: ",
                   "BEV cells of 1.5625 m (not the paper's 0.5)",
                   "(target 1.25x)", "(target 1.2x)"):
        assert needle in out.stdout, out.stdout
    ebc = next(line for line in out.stdout.splitlines() if line.strip().startswith("ebc "))
    base_f, base_b, full_f, full_b = map(float, ebc.split()[1:5])
    assert base_f == base_b == 0.0 and full_f > 0 and full_b > 0  # only the full model has it


@pytest.mark.bench
def test_bf16_training_benchmark_runs_two_real_trainings(synth_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_bf16_train.py"),
                          "--dataroot", str(synth_root), "--steps", "5", "--image-size", "112x64",
                          "--batch-size", "1", "--val-samples", "1", "--out",
                          str(tmp_path / "runs"),  # a 48x48 grid: bf16 is emulated on AVX2
                          "--train-args", "--bev-range 24 --bev-resolution 1"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("loss fp32", "loss bf16", "seconds per step", "held-out IoU"):
        assert needle in out.stdout, out.stdout
    assert (tmp_path / "runs" / "bf16_curves.png").stat().st_size > 10_000
    for run in ("fp32", "bf16"):  # two real runs, each with its own checkpoint and log
        assert (tmp_path / "runs" / run / "last.pt").exists()


def test_iou_thresholds_agrees_with_the_metric_at_one_half(tmp_path):
    import importlib.util

    from oebevseg_core.deploy.scoring import evaluate_checkpoints
    from oebevseg_core.synth.config import SynthConfig
    from oebevseg_core.synth.generate import generate

    spec = importlib.util.spec_from_file_location("iou_thresholds",
                                                  ROOT / "bench" / "iou_thresholds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    import torch

    p = torch.tensor([0.1, 0.4, 0.35, 0.8])
    assert mod.roc_auc(p, torch.tensor([False, True, False, True])) == 1.0
    assert mod.roc_auc(p, torch.tensor([False, False, True, True])) == 0.75

    world = generate(SynthConfig(scenes=2, samples_per_scene=2, seed=6, image_width=480,
                                 image_height=270, val_fraction=0.5, workers=1),
                     tmp_path / "nuscenes", progress=False)
    ckpt = ROOT / "models" / "demo_cl.pt"
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "iou_thresholds.py"),
                          "--checkpoint", str(ckpt), "--dataroot", str(world), "--frames", "0"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    lines = {ln.split(":")[0].strip(): ln.split(":")[1].strip() for ln in out.stdout.splitlines()
             if ":" in ln}
    counts = evaluate_checkpoints([ckpt], str(world), "v1.0-mini", "val", progress=False)
    want = counts[str(ckpt)].to_dict()["iou"]["unfiltered"]["all"]
    assert float(lines["IoU at p > 0.5"]) == round(want, 3)
    assert 0.5 < float(lines["ROC AUC"]) <= 1.0


def run_forward_benchmark(*argv):
    return subprocess.run([sys.executable, str(ROOT / "bench" / "bench_forward.py"), "--rounds",
                           "1", "--threads", "1", *argv], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


@pytest.mark.bench
@pytest.mark.parametrize("argv", [(), ("--preset", "cpu", "--modality", "c")],
                         ids=["demo checkpoint", "cpu preset"])
def test_forward_benchmark_times_every_stage(argv):
    out = run_forward_benchmark(*argv)
    assert out.returncode == 0, out.stderr
    head = out.stdout.splitlines()[0]
    assert head.startswith("preset cpu, random weights (c, 224x480)" if argv else
                           "demo_cl.pt (cl, 224x480)"), head
    stages = {ln.split()[0]: float(ln.split()[1]) for ln in out.stdout.splitlines()[1:]}
    for name in ("encoder", "lifting", "ebc", "pv_enhance", "decoder", "encoder.stem"):
        assert stages[name] > 0, out.stdout
    total = float(out.stdout.split("forward ")[1].split()[0])
    assert sum(v for k, v in stages.items() if "." not in k) <= total * 1.01


@pytest.mark.parametrize("argv, message", [
    (("--preset", "bogus"), "--preset 'bogus': choose from ['cpu', 'lite', 'paper', "
                            "'simplebev_rad', 'simplebev_rgb', 'tiny']"),
    (("--preset", "cpu", "--image-size", "100x7"), "--image-size: size '100x7'"),
])
def test_forward_benchmark_refuses_bad_arguments_in_one_line(argv, message):
    out = run_forward_benchmark(*argv)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_training_benchmark_refuses_bad_arguments_in_one_line(tmp_path):
    def run(*argv):
        return subprocess.run([sys.executable, str(ROOT / "bench" / "bench_train.py"), *argv],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)

    bad = run("--dataroot", str(tmp_path), "--preset", "bogus")
    assert bad.returncode == 2 and "invalid choice: 'bogus'" in bad.stderr, bad.stderr
    bad = run("--dataroot", str(tmp_path), "--minutes", "nan")
    assert bad.returncode == 2 and "--minutes must be > 0, got nan" in bad.stderr, bad.stderr
    (tmp_path / "a_file").write_text("mine")
    bad = run("--dataroot", str(tmp_path), "--out", str(tmp_path / "a_file"))
    assert bad.returncode == 2 and "is a file, not a folder" in bad.stderr, bad.stderr
    assert (tmp_path / "a_file").read_text() == "mine"
    # A row whose training fails: the trainer's own line, then which row stopped, no traceback.
    bad = run("--dataroot", str(tmp_path / "missing"), "--minutes", "1", "--out",
              str(tmp_path / "runs"))
    assert bad.returncode == 1, bad.stderr
    assert "does not exist" in bad.stderr and "row c seed 0 stopped" in bad.stderr, bad.stderr
    assert "Traceback" not in bad.stderr
    bad = run("--dataroot", str(tmp_path), "--steps", "0")
    assert bad.returncode == 2 and "--steps must be >= 1, got 0" in bad.stderr, bad.stderr
    # Fixed steps: no calibration run, the rows' seed is the one asked for.
    bad = run("--dataroot", str(tmp_path / "missing"), "--steps", "3", "--seed", "2", "--rows",
              "baseline", "--out", str(tmp_path / "fixed"))
    assert bad.returncode == 1 and "row baseline seed 2 stopped" in bad.stderr, bad.stderr
    assert not (tmp_path / "fixed" / "baseline_seed2" / "calibration").exists()


@pytest.mark.bench
def test_frame_transport_benchmark_checks_what_the_child_got():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_frame_transport.py"),
                          "--rounds", "2", "--image-size", "48x32"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "frame (32x48 images" in lines[0]
    for name in ("pipe", "shared memory"):
        row = next(line for line in lines if line.strip().startswith(name + ":"))
        assert float(row.split("wall")[1].split("ms")[0]) > 0, row


@pytest.mark.bench
def test_instance_benchmark_times_the_forward_and_the_grouping(synth_root):
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_instances.py"),
                          "--dataroot", str(synth_root), "--frames", "1"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("host: ")
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("grouping / forward"))
    assert 0.0 < float(line.split(":")[1].split("%")[0]) < 100.0


def test_node_benchmark_refuses_a_bag_directory_that_is_not_a_bag(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_node.py"), "--bag",
                          str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2
    assert f"--bag {tmp_path}: not a bag written by `oebevseg convert`" in out.stderr


@pytest.mark.bench
def test_bev_backward_benchmark_checks_and_times_both_passes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_bev_backward.py"),
                          "--rounds", "1"], capture_output=True, text=True, timeout=300,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.rstrip().endswith("x")
            and ("instance norm" in line or "patch tokens" in line)]
    assert len(rows) == 6, out.stdout
    for line in rows:
        torch_ms, ours_ms = map(float, line.split()[-3:-1])
        assert torch_ms > 0 and ours_ms > 0


def test_training_stage_benchmark_refuses_a_set_malloc_and_an_unusable_grid():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_train_stages.py"),
                          "--presets", "tiny"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env={**os.environ, "MALLOC_TRIM_THRESHOLD_": "0"})
    assert out.returncode == 2
    assert "MALLOC_TRIM_THRESHOLD_" in out.stderr and "--malloc system" in out.stderr
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_train_stages.py"),
                          "--presets", "tiny", "--bev-resolution", "2"], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "--bev-resolution 2: grid 50x50 must be divisible" in \
        bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_decode_benchmark_times_both_decoders_at_every_reduction_and_refuses_bad_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_decode.py"), "--size",
                          "320x180", "--rounds", "2"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith("1/")]
    assert [r[0] for r in rows] == ["1/1", "1/2", "1/4", "1/8"], out.stdout
    assert all(float(v) > 0 for r in rows for v in r[1:]), out.stdout
    for args, said in ((["--quality", "101"], "--quality: must be at most 100"),
                       (["--size", "0x0"], "image size must be at least 1x1")):
        bad = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_decode.py"), *args],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert bad.returncode == 2 and said in bad.stderr and "Traceback" not in bad.stderr, \
            bad.stderr


@pytest.mark.bench
def test_the_side_by_side_benchmark_counts_flops_and_refuses_careless_calls(tmp_path):
    """Our full model and baseline at tiny sizes (SimpleBEV's own too where SIMPLEBEV_CHECKOUT
    names a checkout): the table, its FLOPs (a step's are a forward's and more), the stages;
    then each refusal in one line."""
    def run(*argv):
        return subprocess.run([sys.executable, str(ROOT / "bench" / "bench_vs_simplebev.py"),
                               *argv], capture_output=True, text=True, timeout=300, cwd=ROOT)

    checkout = os.environ.get("SIMPLEBEV_CHECKOUT")
    models = ["ours-full", "ours-baseline"] + (["simplebev"] if checkout else [])
    out = run("--models", *models, "--preset", "tiny", "--image-size", "112x64", "--grid",
              "16x2x16", "--rounds", "1", *(["--simplebev", checkout] if checkout else []))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("host: ") and "machine: sgemm 2048^3" in out.stdout
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in out.stdout.splitlines() if line.startswith("| ") and "---" not in line
            and not line.startswith("| model")}
    assert set(rows) == set(models), out.stdout
    for name, cells in rows.items():
        fwd_gflop, step_gflop, rss = float(cells[2]), float(cells[3]), float(cells[6])
        assert 0 < fwd_gflop < step_gflop and rss > 0, (name, cells)
    assert float(rows["ours-full"][3]) > float(rows["ours-baseline"][3])  # EBC and CIOE
    stages = [line.split()[1] for line in out.stdout.splitlines()
              if line.startswith("  ours-full ")]
    assert {"encoder", "lifting", "ebc", "decoder", "pv_enhance"} <= set(stages), out.stdout

    for argv, message in [(("--models", "simplebev"), "needs --simplebev CHECKOUT"),
                          (("--simplebev", str(tmp_path)), "is not a checkout of "
                                                           "aharley/simple_bev"),
                          (("--grid", "32x4"), "write ZxYxX"),
                          (("--grid", "32x4x16"), "Z and X must be equal")]:
        bad = run(*argv)
        assert bad.returncode == 2 and message in bad.stderr, (argv, bad.stderr)
        assert "Traceback" not in bad.stderr
