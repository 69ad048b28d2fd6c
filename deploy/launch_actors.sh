#!/usr/bin/env bash
# Start N actor processes on this machine with consecutive --actor-id values; Ctrl-C stops them all.
# usage: deploy/launch_actors.sh N [coop actor flags...]   (ids start at $ACTOR_ID_BASE, default 0)
set -euo pipefail
n=${1:?usage: launch_actors.sh N [coop actor flags...]}
shift
base=${ACTOR_ID_BASE:-0}
pids=()
trap 'kill -TERM "${pids[@]}" 2>/dev/null; wait' INT TERM
for ((i = 0; i < n; i++)); do
  OMP_NUM_THREADS=1 coop actor --actor-id $((base + i)) "$@" &
  pids+=($!)
done
wait
