#!/usr/bin/env bash
# Rollout throughput against batch size (1e3..1e6 scenarios, float32) on one GPU, with
# compile times: `mvem-fdi bench --device gpu` (fdi/commands/bench/_gpu.py).
#
# On the GPU host, in the project's environment with a CUDA build of JAX, e.g.
#   pip install -U "jax[cuda12]"
# then
#   experiments/gpu_bench.sh [OUT.json] [extra bench flags, e.g. --batches 1000,100000]
# Writes OUT.json (default results/bench/gpu.json) and OUT.md beside it.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-results/bench/gpu.json}"
shift || true
export PYTHONPATH="${PWD}${PYTHONPATH:+:${PYTHONPATH}}"
export MVEM_FDI_CACHE=off  # honest compile times
python - <<'PY'
import jax
backend = jax.default_backend()
print(f"gpu_bench: JAX {jax.__version__} on {backend}: {jax.devices()}")
if backend == "cpu":
    print("gpu_bench: warning: no accelerator found, the curve runs on the CPU")
PY
python -m fdi.commands bench --device gpu --out "${out}" "$@"
