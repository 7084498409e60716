#!/bin/bash
# More actors for a run that is already going (deploy/slurm/iqrl.sbatch): scale the fleet
# up by submitting this, down by cancelling it. The actors find the learner's address and
# the run's token in the run directory on shared storage, so they also follow a learner
# that was requeued and resumed.
#   IQRL_RUN_DIR=runs/walker-walk-s1-slurm1234 sbatch --ntasks=16 deploy/slurm/actors.sbatch
#   scancel <this job's id>          # scale back down
# For a run of several seeds (submit --seeds) task i joins seed i mod S, so the extra
# actors spread over the seeds (deploy/bin/actor-start).
# Environment: IQRL_RUN_DIR (required), IQRL_ENVS (default 4), IQRL_HOME, IQRL_BIN as
# in iqrl.sbatch.
#SBATCH --job-name=iqrl-actors
#SBATCH --partition=cpu --ntasks=8 --cpus-per-task=4 --mem-per-cpu=2G --time=24:00:00
set -euo pipefail

die() { echo "actors.sbatch: error: $*" >&2; exit 2; }
home="${IQRL_HOME:-$SLURM_SUBMIT_DIR}"
export NO_COLOR=1                # logs go to files: no terminal colours
unset IQRL_METRICS_LISTEN        # tasks sharing a node would collide on one address
export IQRL_BIN="${IQRL_BIN:-$home/target/release/iqrl}"
[[ -x "$IQRL_BIN" ]] || die "$IQRL_BIN is not an executable iqrl binary: set IQRL_HOME or IQRL_BIN"
run_dir="${IQRL_RUN_DIR:?actors.sbatch: set IQRL_RUN_DIR to the directory of the running run}"
[[ -s "$run_dir/deploy/token" ]] || die "$run_dir/deploy/token missing: is $run_dir a run started by iqrl.sbatch?"
export IQRL_LEARNER_FILE="$run_dir/deploy/learner.url" IQRL_TOKEN_FILE="$run_dir/deploy/token"
if [[ -s "$run_dir/deploy/tls/ca.pem" ]]; then
  # The run's own CA (iqrl.sbatch made it); otherwise set IQRL_TLS_CA to the operator's.
  export IQRL_TLS_CA="$run_dir/deploy/tls/ca.pem" IQRL_TLS_DOMAIN=iqrl-learner
fi
export IQRL_ROLE=train IQRL_ENVS="${IQRL_ENVS:-4}"
srun --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" --kill-on-bad-exit=0 \
  --output="$run_dir/logs/actor-extra-$SLURM_JOB_ID-%t.log" "$home/deploy/bin/actor-start"
