#!/usr/bin/env bash
# The GPU benchmark, for a machine with a GPU, PyTorch 2.11 under `python3` and no Rust:
# runs the learner-only `iqrl` (built without the embedded Python by
# scripts/build-learner-binary; scripts/build-gpu-binary puts it into gpu-bundle/ on an
# x86-64 build machine) against that PyTorch's libtorch. For walker-walk
# and dog-run sizes at the paper configuration it prints updates/s of our update (eager;
# as CUDA graphs; as CUDA graphs that also capture sampling from a device copy of the
# replay), each side by side (alternating rounds, one process each) with the plain
# PyTorch update of bench/torch_update.py, their ratio, GPU memory (peak allocated by
# the caching allocator, the same measure on both sides), and the learner time that 1M
# walker-walk env steps at UTD 1 would take (500k updates at action repeat 2). Each mode
# times ours in fp32 and in bf16 (`system.precision`) and the peer in float32 and under
# torch.autocast in bf16, all in the same rounds.
# Also runs the CUDA tests' binaries when they are present (gpu-bundle/agent_update,
# gpu-bundle/device_replay), the ignored CUDA tests included. Expected to take about 4
# minutes on an H100 (not yet measured).
# Usage: bash bench/gpu.sh [PATH_TO_IQRL]     (default gpu-bundle/iqrl)
# When $IQRL_GPU_LOG_DIR names a folder, the whole output is also kept in
# $IQRL_GPU_LOG_DIR/gpu.log and each test binary's full output in
# $IQRL_GPU_LOG_DIR/<test>.log.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 1
bundle=gpu-bundle
log_dir="${IQRL_GPU_LOG_DIR:-}"
[[ -n $log_dir && -d $log_dir ]] || log_dir=""
if [[ -n $log_dir && -z ${IQRL_GPU_TEED:-} ]]; then
  # Re-run through a pipe (not a process substitution) so that tee has written
  # everything before this script exits.
  IQRL_GPU_TEED=1 bash "${BASH_SOURCE[0]}" "$@" 2>&1 | tee "$log_dir/gpu.log"
  exit "${PIPESTATUS[0]}"
fi
bin="${1:-$bundle/iqrl}"
torch_lib="$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python3 -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda)'
date -u +"date %Y-%m-%dT%H:%M:%SZ"
for test in agent_update device_replay; do
  if [[ -x $bundle/$test ]]; then
    echo "== CUDA tests (learner/tests/$test.rs)"
    out="$(timeout 60 "$bundle/$test" --include-ignored --test-threads 1 2>&1)"
    rc=$?
    if [[ -n $log_dir ]]; then echo "$out" >"$log_dir/$test.log"; fi
    echo "$out" | grep -E '^test |test result|panicked|skipped|error|failed' | tail -30
    echo "(exit status $rc)"
  fi
done
updates="${IQRL_GPU_UPDATES:-300}"
rounds="${IQRL_GPU_ROUNDS:-3}"
# Eager with host sampling; graphs with host sampling; graphs with the sampling captured.
for task in walker-walk dog-run; do
  for mode in "false host" "true host" "true device"; do
    read -r graphs sampling <<<"$mode"
    echo "== $task, cuda_graphs=$graphs replay_sampling=$sampling"
    out="$(timeout 150 "$bin" bench learner --task "$task" --only-task --device cuda \
      --set "system.cuda_graphs=$graphs" --set "system.replay_sampling=$sampling" \
      --precision fp32,bf16 --peer-autocast \
      --updates "$updates" --warmup 20 --rounds "$rounds" --peer python3 2>&1)"
    echo "$out" | tail -n $((rounds + 3))
    ups="$(echo "$out" | grep -o '^result .*' | grep -o 'updates_per_s=[0-9.]*' | head -1 | cut -d= -f2)"
    if [[ $task == walker-walk && -n $ups ]]; then
      python3 -c "print('1M walker-walk env steps (500k updates) at UTD 1: %.1f min of learner time' % (500000 / $ups / 60))"
    fi
  done
done
# Several seeds in one learner (target on a GPU: 3x four single-seed processes):
# 4 and 16 seeds batched against one seed alone and as many single-seed processes.
for seeds in 4 16; do
  echo "== walker-walk, $seeds seeds in one batched update (iqrl bench seeds)"
  timeout 200 "$bin" bench seeds --task walker-walk --device cuda --seeds "$seeds" \
    --updates 50 --warmup 10 --rounds 2 2>&1 | grep -E '^(task|round|result)|rror'
done
