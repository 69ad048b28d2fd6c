"""How far a run's normaliser is from statistics that count each stored transition once (the reference's).

    python -m benchmarks._normaliser_weighting RUN_DIR

Reads RUN_DIR/replay/buffer.snapshot (the replay server's episodes; written once a run passes
`--snapshot-min-env-steps`) and RUN_DIR/checkpoints/latest.pt (the learner's normaliser), and prints per observation
feature and goal dimension: the normaliser's std, the std of every stored transition counted once (obs at t < T; goals
after HER's 'future' relabelling, one draw per transition, as `--normalizer-source episodes` feeds it), the std of the
newest tenth of the episodes, and the ratios. With the default `--normalizer-source batches` a ratio below 1 is the
early data's extra weight: the normaliser divides by too small a std, so that feature's normalised inputs are too large
by 1 / ratio (and reach the +-5 clip sooner). Feature names are FetchPush's / FetchPickAndPlace's (25 observations).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

FETCH_OBJECT_OBS = (
    ["grip_pos"] * 3 + ["object_pos"] * 3 + ["object_rel_pos"] * 3 + ["gripper_state"] * 2 + ["object_rot"] * 3
    + ["object_velp"] * 3 + ["object_velr"] * 3 + ["grip_velp"] * 3 + ["gripper_vel"] * 2
)


def once_statistics(arrays: dict[str, np.ndarray], replay_k: int, clip_obs: float, eps: float, seed: int = 0):
    """(obs Normalizer, goal Normalizer) of every stored transition counted once, HER goals as the reference draws."""
    from common.normalizer import Normalizer
    from replay_server.her import her_normalizer_rows

    obs, ag, dg = arrays["obs"], arrays["achieved_goal"], arrays["desired_goal"]
    o_norm, g_norm = Normalizer(obs.shape[-1], eps), Normalizer(dg.shape[-1], eps)
    rng = np.random.default_rng(seed)
    for a in range(0, len(dg), 1000):
        o, g = her_normalizer_rows(obs[a : a + 1000], ag[a : a + 1000], dg[a : a + 1000], replay_k, rng)
        o_norm.update(np.clip(o, -clip_obs, clip_obs))
        g_norm.update(np.clip(g, -clip_obs, clip_obs))
    return o_norm, g_norm


def table(run_dir: Path) -> list[dict]:
    from common.compat import tomllib
    from common.normalizer import Normalizer
    from learner.checkpoints import load_plain, to_numpy
    from replay_server.snapshot import read_snapshot

    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    lc, rc = cfg.get("learner", {}), cfg.get("replay", {})
    clip_obs, eps, replay_k = lc.get("clip_obs", 200.0), lc.get("norm_eps", 0.01), rc.get("replay_k", 4)
    _, arrays = read_snapshot(run_dir / "replay" / "buffer.snapshot")
    state = load_plain(run_dir / "checkpoints" / "latest.pt")  # weights_only=True: a checkpoint from elsewhere runs no code
    run_o, run_g = Normalizer(arrays["obs"].shape[-1], eps), Normalizer(arrays["desired_goal"].shape[-1], eps)
    run_o.load_state_dict(to_numpy(state["o_norm"]))
    run_g.load_state_dict(to_numpy(state["g_norm"]))
    once_o, once_g = once_statistics(arrays, replay_k, clip_obs, eps)
    e, t = arrays["desired_goal"].shape[:2]
    newest = arrays["obs"][-max(1, e // 10) :, :t].reshape(-1, arrays["obs"].shape[-1])
    newest_std = np.maximum(np.clip(newest, -clip_obs, clip_obs).std(0), eps)
    names = FETCH_OBJECT_OBS if len(run_o.std) == len(FETCH_OBJECT_OBS) else [f"obs{i}" for i in range(len(run_o.std))]
    rows = [{"feature": f"{n}[{i}]", "run_std": float(run_o.std[i]), "once_std": float(once_o.std[i]),
             "newest_std": float(newest_std[i])} for i, n in enumerate(names)]
    rows += [{"feature": f"goal[{i}]", "run_std": float(run_g.std[i]), "once_std": float(once_g.std[i]),
              "newest_std": float("nan")} for i in range(len(run_g.std))]
    print(f"{run_dir}: {e} episodes stored ({e * t} transitions); the normaliser's count is {float(state['o_norm']['count']):.0f} "
          f"({float(state['o_norm']['count']) / (e * t):.1f} per stored transition) at {state.get('updates')} updates")
    return rows


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    rows = table(Path(argv[0]))
    print(f"{'feature':18s} {'normaliser std':>14s} {'once std':>9s} {'newest 10%':>10s} {'ratio to once':>13s} "
          f"{'ratio to newest':>15s}")
    for r in rows:
        print(f"{r['feature']:18s} {r['run_std']:14.4f} {r['once_std']:9.4f} {r['newest_std']:10.4f} "
              f"{r['run_std'] / r['once_std']:13.3f} {r['run_std'] / r['newest_std']:15.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
