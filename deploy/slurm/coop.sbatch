#!/bin/bash
# coop-rl on SLURM, one heterogeneous job:
#   component 0: one GPU node, running the router, the replay server and the learner (this script runs there);
#   component 1: CPU nodes, one actor per task (srun), each a client of the router on component 0's node.
#
#   sbatch deploy/slurm/coop.sbatch                   # from the repository root, with coop installed (README)
#
# sbatch and srun pass the submitting shell's environment on: activate the environment coop is installed in (on
# storage every node sees) before sbatch.
#   COOP_RUN_ID=lift1 COOP_CONFIG=deploy/robosuite_lift.toml sbatch deploy/slurm/coop.sbatch
#
# Settings (environment of sbatch, which passes it on; defaults in the script below): COOP_RUN_ID (default
# slurm-JOBID), COOP_CONFIG (a recipe, deploy/*.toml), COOP_RUN_DIR (default runs/RUN_ID, under the submit
# directory), COOP_PORT (7447), COOP_HEAD (the address the actors reach component 0's node at; default its
# hostname -- set it to the address of a faster network, e.g. an IPoIB one), COOP_DEVICE (cuda).
#
# Authenticated by default: at job start the script makes the run's credentials with `coop credentials` in
# RUN_DIR/credentials/ (owner-only; one directory per role, the router's users file and a password per role, new
# for every start of the job) and gives each component its own role's file. COOP_CREDENTIALS_TLS=1 adds mutual TLS
# to them (a CA whose key is discarded, a key pair per role; the router's certificate names COOP_HEAD and
# 127.0.0.1). The run directory is on shared storage, so the actors' nodes read their role's directory from there:
# the job's user is the only one who can. Instead of these:
#   COOP_TLS=1       mutual TLS with fixed certificates, deploy/zenoh/*.json5 and deploy/certs: their SAN must
#                    name COOP_HEAD, e.g. COOP_TLS_SAN=DNS:localhost,IP:127.0.0.1,DNS:gpu001,DNS:gpu002
#                    deploy/make_test_ca.sh deploy/certs for a partition of two GPU nodes (deploy/README.md,
#                    "Authentication")
#   COOP_OPEN_RUN=1  an open run: no credentials, the router's --open-run (anyone who reaches the port may join).
#
# Sizing:
# - Actors: the second component's task count is the actor count (--nodes x --ntasks-per-node), one core each
#   (--cpus-per-task=1; each steps the recipe's envs_per_actor environments on one thread).
# - How many pay off: the replay server's rate limiter ties env steps to learner updates, about
#   batch_size / samples_per_insert env steps per update (deploy/fetch_push.toml: 512 / 100 = 5.1). So a learner
#   at U updates/s takes about 5.1 x U env steps/s; past that, more actors only wait for the rate limiter. Watch
#   both rates with `coop status --run-id RUN_ID --connect tcp/HEAD:7447` and size the next job from them.
# - Component 0: a GPU, a few cores (router, replay server, the learner and its evaluation episodes, which it
#   steps on the CPU), memory for the replay buffer (capacity transitions, float32; 1M FetchPush transitions are
#   about 0.15 GB). Its memory is per CPU (4 x 8G), as the actors' is: sbatch passes component 0's --mem on to
#   the later components (Slurm 22.05), where it clashes with their --mem-per-cpu and sbatch refuses the job.
# - --time: the FetchPush recipe's 800k env steps take about an hour on a 2-core machine (docs/results.md).
#   SLURM sends the script SIGTERM 120 s before the limit (--signal): the learner checkpoints and exits.
# - The run directory must be on storage every GPU node sees (the submit directory usually is): a requeued job
#   (node failure, preemption, `scontrol requeue JOBID`) keeps its job id, hence its run id and run directory, and
#   resumes: the learner from its checkpoint (deploy/learner.sh), the replay server from its snapshot.
# - Actors take no --actor-id: `coop actor` without one picks an id of its own, unique in the run, from its Zenoh
#   session (the multi-machine work of issue 15).
#
#SBATCH --job-name=coop-rl
#SBATCH --output=coop-rl-%j.out
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
#SBATCH --partition=gpu
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=4
#SBATCH --gres=gpu:1
#SBATCH --mem-per-cpu=8G
#SBATCH hetjob
#SBATCH --partition=cpu
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=16
#SBATCH --cpus-per-task=1
#SBATCH --mem-per-cpu=2G
set -uo pipefail

cd "${SLURM_SUBMIT_DIR:-.}" || exit 1
run_id=${COOP_RUN_ID:-slurm-${SLURM_JOB_ID:-local}}
config=${COOP_CONFIG:-deploy/fetch_push.toml}
run_dir=${COOP_RUN_DIR:-runs/$run_id}
port=${COOP_PORT:-7447}
head=${COOP_HEAD:-$(hostname)}
proto=tcp
[[ -n ${COOP_TLS:-}${COOP_CREDENTIALS_TLS:-} ]] && proto=tls
credentials=$run_dir/credentials
export OMP_NUM_THREADS=1

# A role's Zenoh configuration: the fixed TLS files with COOP_TLS, none for an open run ('' = no file), else its
# own file of the run's credentials.
zenoh_config() {
  if [[ -n ${COOP_TLS:-} ]]; then echo "deploy/zenoh/$1.json5"
  elif [[ -z ${COOP_OPEN_RUN:-} ]]; then echo "$credentials/$1/$1.json5"; fi
}
# The router refuses to listen beyond loopback without authentication: an open run says so.
router_open() { if [[ -n ${COOP_OPEN_RUN:-} && -z ${COOP_TLS:-} ]]; then echo --open-run; else echo --no-open-run; fi; }
# The run's credentials, new at every start of the job (a requeued job restarts every component).
make_credentials() {
  [[ -n ${COOP_TLS:-}${COOP_OPEN_RUN:-} ]] && return 0
  mkdir -p "$run_dir" &&
    coop credentials --run-id "$run_id" --out "$credentials" --force --router-host "$head" --router-host 127.0.0.1 \
      --listen "$proto/0.0.0.0:$port" --connect "$proto/$head:$port" ${COOP_CREDENTIALS_TLS:+--tls} >/dev/null
}

echo "coop.sbatch: run $run_id, run directory $run_dir, router $proto/$head:$port"
make_credentials || { echo "coop.sbatch: coop credentials failed" >&2; exit 1; }

coop router --listen "$proto/0.0.0.0:$port" --zenoh-config "$(zenoh_config router)" "$(router_open)" &
router=$!
# Everything on this node reaches the router on loopback (the TLS certificates' default SAN has 127.0.0.1).
coop replay --config "$config" --run-id "$run_id" --run-dir "$run_dir" --mode client \
  --connect "$proto/127.0.0.1:$port" --zenoh-config "$(zenoh_config replay)" &
replay=$!
srun --het-group=1 --kill-on-bad-exit=0 \
  coop actor --config "$config" --run-id "$run_id" --mode client \
  --connect "$proto/$head:$port" --zenoh-config "$(zenoh_config actor)" &
actors=$!
deploy/learner.sh "$run_dir" --config "$config" --run-id "$run_id" --mode client \
  --connect "$proto/127.0.0.1:$port" --device "${COOP_DEVICE:-cuda}" --zenoh-config "$(zenoh_config learner)" &
learner=$!

# scancel, the time limit (--signal) or a requeue: the learner checkpoints and exits; the rest stop with it.
trap 'kill -TERM "$learner" "$replay" "$actors" 2>/dev/null' TERM INT
status=0
wait "$learner" || status=$?
while kill -0 "$learner" 2>/dev/null; do  # a trapped signal ends `wait` early: let the learner finish
  wait "$learner" || status=$?
done

# At the budget the learner stops the run: the replay server and the actors exit by themselves. Give them a
# minute (a learner that failed sent no stop), then end what is left, router last.
deadline=$((SECONDS + 60))
while ((SECONDS < deadline)) && { kill -0 "$replay" 2>/dev/null || kill -0 "$actors" 2>/dev/null; }; do
  sleep 1
done
kill -TERM "$replay" "$actors" 2>/dev/null
wait "$replay" "$actors" 2>/dev/null
kill -TERM "$router" 2>/dev/null
wait "$router" 2>/dev/null
echo "coop.sbatch: learner exited with $status"
exit "$status"
