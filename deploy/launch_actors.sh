#!/usr/bin/env bash
# Start N actor processes on this machine; Ctrl-C stops them all.
# usage: deploy/launch_actors.sh N [coop actor flags...]
# Each actor derives its own id from its Zenoh session id (skipping ids alive in the run), so machines started with
# this script never collide. Set ACTOR_ID_BASE to give consecutive explicit --actor-id values instead (ACTOR_ID_BASE,
# ACTOR_ID_BASE+1, ...; keep each machine's range apart, and below 1024, where derived ids never go).
set -euo pipefail
n=${1:?usage: launch_actors.sh N [coop actor flags...]}
shift
pids=()
trap 'kill -TERM "${pids[@]}" 2>/dev/null; wait' INT TERM
for ((i = 0; i < n; i++)); do
  if [[ -n "${ACTOR_ID_BASE:-}" ]]; then
    OMP_NUM_THREADS=1 coop actor --actor-id $((ACTOR_ID_BASE + i)) "$@" &
  else
    OMP_NUM_THREADS=1 coop actor "$@" &
  fi
  pids+=($!)
done
wait
