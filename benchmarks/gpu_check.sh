#!/usr/bin/env bash
# The GPU path in one prepared run, under 10 minutes on one GPU (CPU too, with small sizes):
#   benchmarks/gpu_check.sh [OUT]                  # default OUT: $OUT or gpu_check_out
# Sizes (environment): GPU_CHECK_SEEDS (1,8,64,512), GPU_CHECK_TIMESTEPS (300000),
# GPU_CHECK_STUDY_SEEDS (128; 0 skips the fidelity batch), GPU_CHECK_STUDY_FRACTION (0.1), GPU_CHECK_STUDY_SCALE (paper: its
# evaluation length; smoke: 1,000 steps), GPU_CHECK_MAX_BATCH (512),
# GPU_CHECK_TIMEOUT (540 s for the whole check). Needs only what the repository installs, plus jax
# with CUDA on a GPU machine (pip install -U "jax[cuda12]" within the pinned range).
# Everything lands as JSON under OUT (device.json, bench_K.json, fidelity_batch.json, summary.json).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="${1:-${OUT:-gpu_check_out}}"
mkdir -p "$out"
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # so the memory high-water mark is the program's own
export PBD_JAX_CACHE="${PBD_JAX_CACHE:-$out/jax_cache}"
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/nvidia-smi.csv" || true
fi
timeout "${GPU_CHECK_TIMEOUT:-540}" python "$here/gpu_check.py" --out "$out" \
  --seeds "${GPU_CHECK_SEEDS:-1,8,64,512}" --timesteps "${GPU_CHECK_TIMESTEPS:-300000}" \
  --study-seeds "${GPU_CHECK_STUDY_SEEDS:-128}" --study-fraction "${GPU_CHECK_STUDY_FRACTION:-0.1}" \
  --study-scale "${GPU_CHECK_STUDY_SCALE:-paper}" \
  --max-batch "${GPU_CHECK_MAX_BATCH:-512}"
python - "$out" <<'EOF'
import json, sys
s = json.load(open(f"{sys.argv[1]}/summary.json"))
d = s["device"]
print(f"device: {d['kind']} ({d['backend']}, {d['count']}), jax {d['jax']}")
for k, b in s["bench"].items():
    print(f"bench {k:>4} seeds: {b['steps_per_s']:>14,.0f} env steps/s  compile {b['compile_s']:6.1f} s")
f = s["fidelity_batch"]
if f:
    print(f"fidelity batch: {f['runs']} runs in {f['batches']} batch(es), {f['wall_s']:.1f} s, "
          f"{f['steps_per_s_all']:,.0f} env steps/s in all, compile {f['compile_s_max']:.1f} s")
m = s["memory_high_water"]
print("memory high-water: " + ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in m.items()))
EOF
