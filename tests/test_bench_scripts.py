"""The benchmark scripts run (small sizes on CPU) and print their figures."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_runs_on_cpu_with_small_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "gpu_check.py"), "--small"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("forward latency tiny", "float32", "bfloat16", "training step batch 1",
                   "selective_scan d=64"):
        assert needle in out.stdout, out.stdout


def test_model_benchmark_runs_at_small_sizes():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_model.py"), "--small"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for needle in ("speed-up over the loop", "state kept in float32", "surround+bev+pv",
                   "full model, modality cr", "of its baseline", "= EBC + CIOE",
                   "bf16 autocast"):
        assert needle in out.stdout, out.stdout
