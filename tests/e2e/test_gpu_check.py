"""benchmarks/gpu_check.sh runs on CPU with tiny sizes and leaves its JSON."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _check(tmp_path, study_seeds: str):
    env = {**os.environ, "GPU_CHECK_SEEDS": "1", "GPU_CHECK_TIMESTEPS": "1024", "GPU_CHECK_STUDY_SEEDS": study_seeds,
           "GPU_CHECK_STUDY_FRACTION": "0.001", "GPU_CHECK_STUDY_SCALE": "smoke",
           "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    out = tmp_path / "out"
    r = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_check.sh"), str(out)], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["device"]["backend"] == "cpu" and s["bench"]["1"]["steps_per_s"] > 0
    assert (out / "bench_1.json").is_file() and "memory high-water" in r.stdout
    return s


def test_gpu_check_smoke_on_cpu(tmp_path):
    """The bench stage and the summary (CI); the fidelity batch is the slow test below."""
    assert _check(tmp_path, "0")["fidelity_batch"] is None


@pytest.mark.slow  # a study batch's training and evaluation compile: minutes beside another worker
def test_gpu_check_with_the_fidelity_batch(tmp_path):
    s = _check(tmp_path, "1")
    assert s["fidelity_batch"]["runs"] == 4 and s["fidelity_batch"]["batches"] == 1
