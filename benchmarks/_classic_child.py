"""The single-process loop (benchmarks._common.classic_loop) as its own command, timed from its launch.

    python -m benchmarks._classic_child --env FetchReach-v4 --steps 5000 --seed 1 --eval-every 500 \\
        --eval-episodes 20 --stop-at-success 0.95 --started UNIX_TIME

`--started` is when the parent started this command; the last line printed is one JSON object (see
`benchmarks._common.classic_loop_process`). Not a benchmark itself (the leading underscore keeps it out of --list).
"""

from __future__ import annotations

import argparse
import json
import sys

from common.threads import one_blas_thread

one_blas_thread()  # before numpy, as every coop command does

from benchmarks._common import classic_loop  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks._classic_child")
    p.add_argument("--env", required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--stop-at-success", type=float, default=None)
    p.add_argument("--started", type=float, required=True, help="Unix time the parent started this command.")
    p.add_argument("--bench", default="time_to_success")
    a = p.parse_args(argv)
    res = classic_loop(a.env, a.steps, a.bench, seed=a.seed, eval_every=a.eval_every, eval_episodes=a.eval_episodes,
                       stop_at_success=a.stop_at_success)
    print(json.dumps({"startup_s": res.started_unix - a.started, "train_s": res.train_s, "eval_s": res.eval_s,
                      "env_steps": res.env_steps, "updates": res.updates, "evals": [list(e) for e in res.evals]}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
