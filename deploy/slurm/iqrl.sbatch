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

seed="${IQRL_SEED:-1}"
if [[ -z "${IQRL_RUN_DIR:-}" ]]; then
  [[ -n "${IQRL_TASK:-}" ]] || die "set IQRL_TASK (a new run) or IQRL_RUN_DIR (resume a run)"
  IQRL_RUN_DIR="${IQRL_RUNS:-$SLURM_SUBMIT_DIR/runs}/${IQRL_TASK}-s${seed}-slurm${SLURM_JOB_ID}"
fi
export IQRL_RUN_DIR IQRL_SEED="$seed"
run_dir="$IQRL_RUN_DIR"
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
metrics_listen=""
[[ -n "${IQRL_METRICS_PORT:-}" ]] && metrics_listen="0.0.0.0:$IQRL_METRICS_PORT"
IQRL_LISTEN="0.0.0.0:${IQRL_PORT:-0}" IQRL_ADDR_FILE="$share/learner.addr" \
  IQRL_PID_FILE="$share/learner.pid" IQRL_METRICS_LISTEN="$metrics_listen" \
  srun --het-group=0 --ntasks=1 --cpus-per-task="$learner_cpus" --overlap \
  --output="$run_dir/logs/learner-$tag.log" "$bindir/learner-start" &
learner=$!

# Ready when it has bound; give up if it exits first.
for _ in $(seq 1 "${IQRL_LEARNER_WAIT_S:-600}"); do
  [[ -s "$share/learner.addr" ]] && break
  kill -0 "$learner" 2>/dev/null || { wait "$learner" || true; die "the learner exited before listening; see $run_dir/logs/learner-$tag.log"; }
  sleep 1
done
[[ -s "$share/learner.addr" ]] || die "the learner did not bind in time; see $run_dir/logs/learner-$tag.log"
port="$(sed 's/.*://' "$share/learner.addr")"
url="$scheme://$host:$port"
echo "$url" >"$share/learner.url.tmp" && mv "$share/learner.url.tmp" "$share/learner.url"
if [[ -n "$metrics_listen" ]]; then
  # A file_sd_configs target: point Prometheus at RUN_DIR/deploy/prometheus-targets.json
  # (or a glob over the runs) and it finds the learner wherever the job landed.
  printf '[{"targets": ["%s:%s"], "labels": {"job": "iqrl-learner", "slurm_job_id": "%s", "run": "%s"}}]\n' \
    "$host" "$IQRL_METRICS_PORT" "$SLURM_JOB_ID" "$(basename "$run_dir")" >"$share/prometheus-targets.json.tmp"
  mv "$share/prometheus-targets.json.tmp" "$share/prometheus-targets.json"
  log "learner metrics at http://$host:$IQRL_METRICS_PORT/metrics"
fi
log "learner listening at $url; starting the eval actor and ${SLURM_NTASKS_HET_GROUP_1:-?} train actors"

IQRL_LEARNER="$url" IQRL_ROLE=eval IQRL_ENVS="${IQRL_EVAL_ENVS:-}" \
  srun --het-group=0 --ntasks=1 --cpus-per-task=1 --overlap \
  --output="$run_dir/logs/eval-$tag.log" "$bindir/actor-start" &
evaluator=$!
IQRL_LEARNER="$url" IQRL_ROLE=train IQRL_ENVS="${IQRL_ENVS:-4}" \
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
  kill -0 "$actors" 2>/dev/null || kill -0 "$evaluator" 2>/dev/null || break
  sleep 1
done
kill -TERM "$actors" "$evaluator" 2>/dev/null || true
wait "$actors" "$evaluator" 2>/dev/null || true

if [[ $requeue == 1 ]]; then
  log "requeueing job $SLURM_JOB_ID to resume from the last checkpoint"
  scontrol requeue "$SLURM_JOB_ID"
fi
log "done"
exit "$rc"
