#!/bin/sh
# `coop learner` that resumes its run when the run directory already holds a checkpoint -- what `coop train` does
# for a learner it restarts (coop/launcher.py, resume_flag). For learners that a supervisor restarts: Docker's
# restart policy (compose.yaml), a Kubernetes Deployment (k8s/learner.yaml), a requeued SLURM job
# (slurm/coop.sbatch), systemd's Restart= (systemd/coop-learner.service). A plain `coop learner` would start the
# run over in the same directory; `coop learner --resume` on the first start fails (no checkpoint yet).
#
#   deploy/learner.sh RUN_DIR [coop learner flags...]        # RUN_DIR is passed on as --run-dir
set -eu
if [ $# -lt 1 ]; then
  echo "usage: $0 RUN_DIR [coop learner flags...]" >&2
  exit 2
fi
run_dir=$1
shift
if [ -e "$run_dir/checkpoints/latest.pt" ] || ls "$run_dir"/checkpoints/env_steps_*.pt >/dev/null 2>&1; then
  echo "[learner.sh] $run_dir holds a checkpoint: resuming" >&2
  set -- --resume "$@"
fi
exec "${COOP:-coop}" learner --run-dir "$run_dir" "$@"
