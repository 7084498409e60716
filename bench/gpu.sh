#!/usr/bin/env bash
# The GPU benchmark, for a machine with a GPU, PyTorch 2.11 under `python3` and no Rust:
# runs a prebuilt learner-only `iqrl` (scripts/build-gpu-binary, built on an x86-64 dev
# machine without the embedded Python) against that PyTorch's libtorch. For walker-walk
# and dog-run sizes at the paper configuration it prints updates/s of our update, eager
# and as CUDA graphs, each side by side (alternating rounds, one process each) with the
# plain PyTorch update of bench/torch_update.py, their ratio, GPU memory (peak allocated by
# the caching allocator, the same measure on both sides), and the learner time that 1M
# walker-walk env steps at UTD 1 would take (500k updates at action repeat 2).
# Also runs the CUDA tests' binary when one was carried (.device/agent_update).
# Finishes in about 3 minutes on an H100.
# Usage: bash bench/gpu.sh [PATH_TO_IQRL]     (default .device/iqrl)
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bin="${1:-.device/iqrl}"
torch_lib="$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python3 -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda)'
date -u +"date %Y-%m-%dT%H:%M:%SZ"
if [[ -x .device/agent_update ]]; then
  echo "== CUDA tests (learner/tests/agent_update.rs)"
  timeout 120 .device/agent_update --test-threads 1 cuda 2>&1 | tail -8
fi
updates="${IQRL_GPU_UPDATES:-1000}"
rounds="${IQRL_GPU_ROUNDS:-3}"
for task in walker-walk dog-run; do
  for graphs in false true; do
    echo "== $task, cuda_graphs=$graphs"
    out="$(timeout 240 "$bin" bench learner --task "$task" --only-task --device cuda \
      --set "system.cuda_graphs=$graphs" --updates "$updates" --warmup 20 --rounds "$rounds" \
      --peer python3 2>&1)"
    echo "$out" | tail -n $((rounds + 2))
    ups="$(echo "$out" | grep -o '^result .*' | grep -o 'updates_per_s=[0-9.]*' | head -1 | cut -d= -f2)"
    if [[ $task == walker-walk && -n $ups ]]; then
      python3 -c "print('1M walker-walk env steps (500k updates) at UTD 1: %.1f min of learner time' % (500000 / $ups / 60))"
    fi
  done
done
