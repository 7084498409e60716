#!/bin/bash
# One iQRL run on Slurm as a heterogeneous job:
#   component 0 (GPU node): the learner, plus one eval-role actor beside it
#   component 1 (CPU nodes): K train-role actors, one per task (K = --ntasks below)
# The learner's address and a token generated for the run are handed to the actors
# through the run directory on shared storage, which also receives every output
# (config.toml, eval.csv, train.csv, checkpoints/, tb/, logs/). When the learner ends
# (its env-step budget spent, or a failure) the actors are stopped and the job ends
# with the learner's exit status.
#
# Restarts: the job is requeueable. On a requeue (preemption with PreemptMode=REQUEUE,
# `scontrol requeue`, or the time limit: Slurm signals USR1 120 s before it and the
# script requeues itself) the job keeps its id, so it finds its run directory again and
# the learner resumes from the last checkpoint (deploy/bin/learner-start). A cancelled
# run continues by submitting again with IQRL_RUN_DIR set to its run directory.
#
# Submit with deploy/slurm/submit (flags for task, seed, actors, GPU request, ...), or
# directly: IQRL_TASK=cartpole-swingup sbatch deploy/slurm/iqrl.sbatch from the
# repository root (on shared storage, built with scripts/iqrl or cargo build --release).
# Environment (exported to the job by sbatch):
#   IQRL_TASK      (required for a new run) dm_control task, e.g. walker-walk
#   IQRL_SEED      run seed (default 1)
#   IQRL_SEEDS     instead, several seeds in one learner, e.g. 1,2,3 (`iqrl learner
#                  --seeds`, their updates batched): the run directory is a group
#                  (one s<seed>/ per seed, default $IQRL_RUNS/<task>-seeds1-2-3-slurm<jobid>),
#                  there is one eval actor per seed and the train actor tasks are
#                  spread over the seeds round-robin (task i serves seed i mod S)
#   IQRL_SET       whitespace-separated SECTION.KEY=VALUE config overrides
#   IQRL_CONFIG    a TOML config file
#   IQRL_ENVS      environments per train actor (default 4)
#   IQRL_EVAL_ENVS environments of the eval actor (default: iqrl actor's)
#   IQRL_RUNS      shared parent folder of run directories (default $SLURM_SUBMIT_DIR/runs)
#   IQRL_RUN_DIR   the run directory (default $IQRL_RUNS/<task>-s<seed>-slurm<jobid>);
#                  an existing one is resumed
#   IQRL_HOME      repository root on shared storage (default $SLURM_SUBMIT_DIR)
#   IQRL_BIN       iqrl binary (default $IQRL_HOME/target/release/iqrl)
#   IQRL_PORT      learner port (default: any free one, as bound by the learner)
#   IQRL_LEARNER_HOST  name the actors use for the learner node (default: its hostname)
#   IQRL_TLS_CERT, IQRL_TLS_KEY, IQRL_TLS_CA   TLS for the gRPC link, when set
#   IQRL_METRICS_PORT  serve the learner's Prometheus metrics on this port of its node
#                  (default: off); the target is written for Prometheus' file-based
#                  discovery to RUN_DIR/deploy/prometheus-targets.json while it runs
#
#SBATCH --job-name=iqrl
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
#SBATCH --partition=gpu --gres=gpu:1 --ntasks=1 --cpus-per-task=8 --mem-per-cpu=8G --time=24:00:00
#SBATCH hetjob
#SBATCH --partition=cpu --ntasks=8 --cpus-per-task=4 --mem-per-cpu=2G --time=24:00:00
set -euo pipefail

log() { echo "iqrl.sbatch [$(date -u +%H:%M:%S)] $*" >&2; }
die() { log "error: $*"; exit 2; }

home="${IQRL_HOME:-$SLURM_SUBMIT_DIR}"
export NO_COLOR=1                # logs go to files: no terminal colours
# Only the learner serves metrics here (IQRL_METRICS_PORT): actors sharing a node would
# collide on one address.
unset IQRL_METRICS_LISTEN
export IQRL_BIN="${IQRL_BIN:-$home/target/release/iqrl}"
[[ -x "$IQRL_BIN" ]] || die "$IQRL_BIN is not an executable iqrl binary: build it on shared storage (scripts/iqrl --help builds it) or set IQRL_BIN"
bindir="$home/deploy/bin"
[[ -x "$bindir/learner-start" ]] || die "$bindir/learner-start not found: set IQRL_HOME to the repository root"
[[ "${SLURM_HET_SIZE:-1}" -ge 2 ]] || die "this is a heterogeneous job script (learner + actors): submit it whole, not with a single component"

seeds="${IQRL_SEEDS:-}"
if [[ -n "$seeds" ]]; then
  [[ "$seeds" =~ ^[0-9]+(,[0-9]+)*$ ]] || die "IQRL_SEEDS wants seeds separated by commas (e.g. 1,2,3), got '$seeds'"
  [[ -z "${IQRL_SEED:-}" ]] || die "set IQRL_SEED (one seed) or IQRL_SEEDS (several), not both"
  name="seeds${seeds//,/-}"
else
  export IQRL_SEED="${IQRL_SEED:-1}"
  name="s$IQRL_SEED"
fi
if [[ -z "${IQRL_RUN_DIR:-}" ]]; then
  [[ -n "${IQRL_TASK:-}" ]] || die "set IQRL_TASK (a new run) or IQRL_RUN_DIR (resume a run)"
  IQRL_RUN_DIR="${IQRL_RUNS:-$SLURM_SUBMIT_DIR/runs}/${IQRL_TASK}-${name}-slurm${SLURM_JOB_ID}"
fi
export IQRL_RUN_DIR
run_dir="$IQRL_RUN_DIR"
# How many seeds the learner serves: those asked for, or those of the group being
# resumed (its s<seed>/ directories), else one. Every seed needs a train actor: a seed
# without one never stores a step, and the seeds' batched updates wait for it.
n_seeds=1
if [[ -n "$seeds" ]]; then
  n_seeds=$(($(tr -cd , <<<"$seeds" | wc -c) + 1))
elif [[ ! -f "$run_dir/config.toml" ]]; then
  group=("$run_dir"/s[0-9]*/config.toml)
  [[ -f "${group[0]}" ]] && n_seeds=${#group[@]}
fi
n_actors="${SLURM_NTASKS_HET_GROUP_1:-1}"
[[ "$n_actors" -ge "$n_seeds" ]] || die "$n_seeds seeds but $n_actors train actor tasks: give every seed at least one (submit --actors)"
share="$run_dir/deploy"          # what the actors read: learner URL and token
mkdir -p "$share" "$run_dir/logs"
rm -f "$share/learner.url"       # a stale address from an earlier start must not be used

# One token per run, made at its first start and kept across requeues so that extra
# actor jobs (deploy/slurm/actors.sbatch) can reconnect to a restarted learner.
export IQRL_TOKEN_FILE="$share/token"
if [[ ! -s "$IQRL_TOKEN_FILE" ]]; then
  (umask 077 && head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$IQRL_TOKEN_FILE.tmp" &&
    mv "$IQRL_TOKEN_FILE.tmp" "$IQRL_TOKEN_FILE")
fi

# TLS for the gRPC link (the token and the actors' secrets must not cross the network in
# plain text): the run's own CA and learner certificate, made at its first start and
# kept across requeues (deploy/bin/make-tls), unless IQRL_TLS_CERT names the operator's.
if [[ -z "${IQRL_TLS_CERT:-}" ]]; then
  "$bindir/make-tls" "$share/tls" iqrl-learner
  export IQRL_TLS_CERT="$share/tls/tls.crt" IQRL_TLS_KEY="$share/tls/tls.key"
  export IQRL_TLS_CA="$share/tls/ca.pem" IQRL_TLS_DOMAIN=iqrl-learner
fi

# The learner runs on the first node of component 0, where this script runs too. It
# binds a free port (or IQRL_PORT) and writes the address it bound to a file.
host="${IQRL_LEARNER_HOST:-$(hostname)}"
scheme=https
restarts="${SLURM_RESTART_COUNT:-0}"
log "job $SLURM_JOB_ID (restart $restarts) run dir $run_dir learner on $host"

learner_cpus="${SLURM_CPUS_PER_TASK_HET_GROUP_0:-1}"
actor_cpus="${SLURM_CPUS_PER_TASK_HET_GROUP_1:-1}"
tag="$SLURM_JOB_ID.$restarts"
rm -f "$share/learner.pid" "$share/learner.addr" "$share/prometheus-targets.json"
# With several seeds, seed k (in seed order) serves gRPC and metrics on the port + k:
# a fixed IQRL_PORT or IQRL_METRICS_PORT takes that many ports from there.
metrics_listen=""
[[ -n "${IQRL_METRICS_PORT:-}" ]] && metrics_listen="0.0.0.0:$IQRL_METRICS_PORT"
IQRL_LISTEN="0.0.0.0:${IQRL_PORT:-0}" IQRL_ADDR_FILE="$share/learner.addr" \
  IQRL_PID_FILE="$share/learner.pid" IQRL_METRICS_LISTEN="$metrics_listen" \
  srun --het-group=0 --ntasks=1 --cpus-per-task="$learner_cpus" --overlap \
  --output="$run_dir/logs/learner-$tag.log" "$bindir/learner-start" &
learner=$!

# Ready when it has bound; give up if it exits first. The addr file is written once, whole:
# "ADDR" for one seed, one "SEED ADDR" line per seed for several.
for _ in $(seq 1 "${IQRL_LEARNER_WAIT_S:-600}"); do
  [[ -s "$share/learner.addr" ]] && break
  kill -0 "$learner" 2>/dev/null || { wait "$learner" || true; die "the learner exited before listening; see $run_dir/logs/learner-$tag.log"; }
  sleep 1
done
[[ -s "$share/learner.addr" ]] || die "the learner did not bind in time; see $run_dir/logs/learner-$tag.log"
mapfile -t ports < <(awk '{print $NF}' "$share/learner.addr" | sed 's/.*://')
mapfile -t seed_of < <(awk '{print (NF > 1) ? $1 : ""}' "$share/learner.addr")
[[ ${#ports[@]} == "$n_seeds" ]] || die "the learner serves ${#ports[@]} seeds, $n_seeds expected; see $share/learner.addr"
# The actors' file: one URL per line, in seed order (deploy/bin/actor-start picks its
# line by task number).
for p in "${ports[@]}"; do echo "$scheme://$host:$p"; done >"$share/learner.url.tmp"
mv "$share/learner.url.tmp" "$share/learner.url"
if [[ -n "$metrics_listen" ]]; then
  # A file_sd_configs target per seed: point Prometheus at RUN_DIR/deploy/prometheus-targets.json
  # (or a glob over the runs) and it finds the learner wherever the job landed.
  targets=()
  for k in "${!ports[@]}"; do
    label=""
    [[ -n "${seed_of[$k]}" ]] && label="$(printf ', "seed": "%s"' "${seed_of[$k]}")"
    targets+=("$(printf '{"targets": ["%s:%s"], "labels": {"job": "iqrl-learner", "slurm_job_id": "%s", "run": "%s"%s}}' \
      "$host" "$((IQRL_METRICS_PORT + k))" "$SLURM_JOB_ID" "$(basename "$run_dir")" "$label")")
  done
  (IFS=,; echo "[${targets[*]}]") >"$share/prometheus-targets.json.tmp"
  mv "$share/prometheus-targets.json.tmp" "$share/prometheus-targets.json"
  log "learner metrics at http://$host:$IQRL_METRICS_PORT/metrics${seed_of[0]:+ (seed k: port + k)}"
fi
log "learner serving ${seed_of[*]:+seeds ${seed_of[*]} }at $(paste -sd' ' "$share/learner.url"); starting $n_seeds eval actor(s) and $n_actors train actors"

export IQRL_LEARNER_FILE="$share/learner.url"
unset IQRL_LEARNER
evaluators=()
for k in $(seq 0 $((n_seeds - 1))); do
  out="$run_dir/logs/eval-$tag.log"
  [[ $n_seeds -gt 1 ]] && out="$run_dir/logs/eval-$tag-s${seed_of[$k]}.log"
  IQRL_ACTOR_INDEX="$k" IQRL_ROLE=eval IQRL_ENVS="${IQRL_EVAL_ENVS:-}" \
    srun --het-group=0 --ntasks=1 --cpus-per-task=1 --overlap \
    --output="$out" "$bindir/actor-start" &
  evaluators+=($!)
done
# Task i of this step serves seed i mod n_seeds (actor-start reads SLURM_PROCID).
IQRL_ROLE=train IQRL_ENVS="${IQRL_ENVS:-4}" \
  srun --het-group=1 --cpus-per-task="$actor_cpus" --kill-on-bad-exit=0 \
  --output="$run_dir/logs/actor-$tag-%t.log" "$bindir/actor-start" &
actors=$!

# Time limit near (USR1) or cancel/preemption (TERM): let the learner stop (and
# checkpoint) first; after USR1 put the job back in the queue to resume.
# The learner is signalled itself (it runs on this node), not through srun, which
# would kill the step outright.
requeue=0
# shellcheck disable=SC2317  # called from the traps below
on_signal() {
  log "got $1: stopping the learner"
  if [[ "$1" == USR1 ]]; then requeue=1; fi
  if [[ -s "$share/learner.pid" ]]; then kill -TERM "$(cat "$share/learner.pid")" 2>/dev/null || true; fi
}
trap 'on_signal USR1' USR1
trap 'on_signal TERM' TERM

rc=0
while true; do
  wait "$learner" && rc=0 || rc=$?
  kill -0 "$learner" 2>/dev/null || break   # >128 from a trapped signal: keep waiting
done
rm -f "$share/learner.url" "$share/learner.pid" "$share/learner.addr" "$share/prometheus-targets.json"
# Actors stop by themselves when the learner reports the budget spent; give them a
# moment, then end their steps.
log "learner exited with status $rc; stopping the actors"
for _ in $(seq 1 "${IQRL_ACTOR_GRACE_S:-20}"); do
  alive=0
  for p in "$actors" "${evaluators[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
  [[ $alive == 1 ]] || break
  sleep 1
done
kill -TERM "$actors" "${evaluators[@]}" 2>/dev/null || true
wait "$actors" "${evaluators[@]}" 2>/dev/null || true

if [[ $requeue == 1 ]]; then
  log "requeueing job $SLURM_JOB_ID to resume from the last checkpoint"
  scontrol requeue "$SLURM_JOB_ID"
fi
log "done"
exit "$rc"
