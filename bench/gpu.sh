#!/usr/bin/env bash
# The GPU benchmark, for a machine with a GPU, PyTorch 2.11 under `python3` and no Rust:
# runs a prebuilt learner-only `iqrl` (scripts/build-gpu-binary, built on an x86-64 dev
# machine without the embedded Python) against that PyTorch's libtorch, and in the same
# run the plain PyTorch update of bench/torch_update.py, at walker-walk and dog-run sizes.
# Prints updates/s of both, their ratio, and GPU memory. Finishes in well under 5 minutes.
# Usage: bash bench/gpu.sh [PATH_TO_IQRL]     (default .device/iqrl)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bin="${1:-.device/iqrl}"
torch_lib="$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python3 -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda)'
updates="${IQRL_GPU_UPDATES:-3000}"
for spec in "walker-walk 24 6 512" "dog-run 223 38 1024"; do
  set -- $spec
  task=$1 obs=$2 act=$3 latent=$4
  echo "== $task (obs $obs, act $act, latent $latent x 2 channels, batch 256, H 5)"
  ours="$("$bin" bench learner --task "$task" --device cuda --updates "$updates" | tee /dev/stderr | grep -o 'updates_per_s=[0-9.]*' | head -1 | cut -d= -f2)"
  peer="$(python3 bench/torch_update.py --device cuda --obs "$obs" --act "$act" --latent "$latent" --updates 500 --warmup 20 | tee /dev/stderr | grep -o 'updates_per_s=[0-9.]*' | cut -d= -f2)"
  python3 -c "print('ratio iqrl/torch on $task: %.2fx' % ($ours / $peer))"
done
