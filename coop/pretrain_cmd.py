"""`coop pretrain-estimators`: fit the single-arm forward models f_A, f_B of the synergy reward and write their file.

    coop pretrain-estimators --env robosuite:TwoArmLift --episodes 100 --out runs/estimators.pt --workers 2
    coop pretrain-estimators --env robosuite:TwoArmLift --episodes 0 --from-hdf5 demos.hdf5 --out est.pt

For each arm, `--episodes` episodes in which only that arm acts (the others held) are collected by `--workers`
worker processes (spawned; each runs `actors.single_arm.collect_single_arm_episodes`), plus the single-arm demos of
any `--from-hdf5` file (robosuite's demonstration format, replayed into our env: common/envs/demonstrations.py). A
random `--val-fraction` of each arm's episodes is held out; the model of arm i (f_A = arm0, f_B = arm1) is fitted
on the rest (learner/forward_models.py). Progress lines go to stdout; the last line is one JSON object with
``model_error`` and ``baseline_error`` (held-out mean L2 error of the predicted next object state, and of the
no-change predictor, per arm), the same per object field (``by_field``), the data sizes and the output file.
"""

from __future__ import annotations

import argparse
import json
import math
import time

from common.log import get_logger

LOG = get_logger("pretrain")

HELP = "Collect single-arm data and fit the synergy reward's single-arm forward models f_A, f_B."


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("pretrain-estimators", help=HELP, description=HELP)
    p.add_argument("--env", default="robosuite:TwoArmLift", help="Two-arm environment id (default: robosuite:TwoArmLift).")
    p.add_argument("--episodes", type=int, default=50, help="Episodes collected per arm (0: only --from-hdf5 data).")
    p.add_argument("--out", required=False, default=None, help="Estimator file to write (.pt), for `coop train --synergy`.")
    p.add_argument("--workers", type=int, default=2, help="Data-collection worker processes (default: 2).")
    p.add_argument("--seed", type=int, default=0, help="Seed of the episodes, the split and the fitting (default: 0).")
    p.add_argument("--epochs", type=int, default=100, help="Training epochs per model (default: 100).")
    p.add_argument("--batch-size", type=int, default=256, help="Minibatch size (default: 256).")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default: 1e-3).")
    p.add_argument("--patience", type=int, default=0,
                   help="Early stopping: epochs without a better held-out loss (default: 0, off).")
    p.add_argument("--val-fraction", type=float, default=0.2, help="Share of each arm's episodes held out (default: 0.2).")
    p.add_argument("--noise", type=float, default=0.2, help="Action noise of the collection (default: 0.2).")
    p.add_argument(
        "--loss",
        choices=("l2", "mse"),
        default="l2",
        help="Training loss on the normalised change: l2, the mean Euclidean distance (what the errors and r_int "
        "measure; default), or mse, the mean squared error per entry. f_joint trains with the same.",
    )
    p.add_argument(
        "--prior",
        choices=("constant-velocity", "none"),
        default="constant-velocity",
        help="What the MLP's change is added to: the object coasting at its observed velocity for one control period "
        "(default), or nothing (the MLP predicts the whole change).",
    )
    p.add_argument("--from-hdf5", action="append", default=None, metavar="FILE",
                   help="robosuite demonstration file whose single-arm demos are added to the data (repeatable).")
    p.add_argument("--horizon", type=int, default=0, help="Episode length of the collection (0: the env's default).")
    p.add_argument("--robots", default="", help="robosuite robots, comma-separated (default: the task's).")
    p.add_argument("--controller", default="", help="robosuite controller (default: osc_position).")
    p.add_argument("--robosuite-step", default="fast", choices=("fast", "native"),
                   help="robosuite's control law computed without its per-substep Python (fast, default) or its own "
                        "env.step (native).")
    return p


def _say(msg: str) -> None:
    LOG.info(f"[pretrain] {msg}")


CHUNK_EPISODES = 10  # at most this many episodes per worker call: a progress line every ~15 s of simulation


def _chunks(episodes: int, workers: int) -> list[tuple[int, int]]:
    """(first episode, count) pieces of one arm's episodes: one per worker, at most CHUNK_EPISODES each."""
    size = min(CHUNK_EPISODES, math.ceil(episodes / max(1, workers)))
    return [(start, min(size, episodes - start)) for start in range(0, episodes, size)]


def collect(env_id: str, options: dict, episodes: int, workers: int, seed: int, noise: float, n_arms: int = 2) -> dict:
    """Single-arm episodes of every arm from `workers` spawned processes: {arm: list of result dicts}."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from actors.single_arm import collect_single_arm_episodes
    from common.threads import one_blas_thread

    one_blas_thread()  # the children inherit the environment: one BLAS thread each
    results: dict[int, list] = {arm: [] for arm in range(n_arms)}
    if episodes <= 0:
        return results
    t0 = time.monotonic()
    done = {arm: 0 for arm in range(n_arms)}
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {}
        for arm in range(n_arms):
            for start, count in _chunks(episodes, workers):
                # Episode i of arm k is reset with seed + 1_000_000 * k + i however the work is split (the action
                # noise, drawn per worker call, does depend on the split).
                fut = pool.submit(collect_single_arm_episodes, env_id, options, arm, count, seed + 1_000_000 * arm + start, noise)
                futures[fut] = (arm, start)
        for fut in as_completed(futures):
            arm, start = futures[fut]
            part = fut.result()
            results[arm].append((start, part))
            done[arm] += part["obs"].shape[0]
            _say(
                f"collected arm{arm}: {done[arm]}/{episodes} episodes "
                f"({sum(done.values())}/{n_arms * episodes} in all, {time.monotonic() - t0:.1f} s)"
            )
    return {arm: [p for _, p in sorted(parts, key=lambda x: x[0])] for arm, parts in results.items()}


def run(args: argparse.Namespace) -> int:
    from common.config import TWO_ARM_ENV_PREFIX, EnvConfig
    from common.extras import require

    if not args.out:
        raise ValueError("out: give --out FILE for the estimator file")
    if not args.env.startswith(TWO_ARM_ENV_PREFIX):
        raise ValueError(f"env: the synergy estimators need a two-arm environment (robosuite:TwoArmLift), not {args.env}")
    for name in ("workers", "epochs", "batch_size"):
        if getattr(args, name) < 1:
            raise ValueError(f"{name}: must be >= 1, got {getattr(args, name)}")
    if args.episodes < 0:
        raise ValueError(f"episodes: must be >= 0, got {args.episodes}")
    if args.episodes == 0 and not args.from_hdf5:
        raise ValueError("episodes: 0 episodes and no --from-hdf5 file: no data to fit on")
    t0 = time.monotonic()
    env_cfg = EnvConfig(
        env=args.env, robots=args.robots, controller=args.controller, horizon=args.horizon,
        robosuite_step=args.robosuite_step,
    )
    env_cfg.validate()
    options = env_cfg.env_options()
    require("learner", "torch")
    require("robosuite")  # checked here: the collecting worker processes would each fail on it
    if args.from_hdf5:
        require("tools", "h5py")

    import torch

    from common.envs import make_env
    from learner.forward_models import (
        ARM_FIELDS,
        OBJECT_CONTEXT,
        OBJECT_FIELDS,
        FitConfig,
        ForwardModel,
        fit_forward_model,
        layout_entries,
        model_layout,
        save_estimators,
        split_episodes,
        transitions_from_episodes,
    )

    torch.set_num_threads(1)
    env = make_env(args.env, **options)
    try:
        layout = layout_entries(env.observation_layout())
        slices = [(s.start, s.stop) for s in env.action_slices]
        n_arms, obs_dim, act_dim = env.n_arms, env.observation_space["observation"].shape[0], env.action_space.shape[0]
        prior_dt = 1.0 / float(env.robosuite_env.control_freq) if args.prior == "constant-velocity" else 0.0
        if n_arms != 2:
            raise ValueError(f"env: {args.env} has {n_arms} arm(s); the synergy estimators need two")
        # episodes[arm]: list of (obs [T+1, o], actions [T, a]) and where each came from
        episodes: dict[int, list] = {arm: [] for arm in range(n_arms)}
        sources: dict[int, dict] = {arm: {"collected": 0, "hdf5": 0} for arm in range(n_arms)}
        skipped_demos = 0
        for path in args.from_hdf5 or ():
            from common.envs.demonstrations import read_demonstrations

            demos = read_demonstrations(path, env)
            for demo in demos:
                if len(demo["arms"]) != 1:
                    skipped_demos += 1
                    continue
                arm = demo["arms"][0]
                episodes[arm].append((demo["obs"], demo["actions"]))
                sources[arm]["hdf5"] += 1
            _say(f"read {len(demos)} demo(s) from {path} ({skipped_demos} in all not single-arm, skipped)")
    finally:
        env.close()

    if args.episodes:
        _say(f"collecting {args.episodes} single-arm episode(s) per arm of {args.env} with {args.workers} worker(s)")
    parts = collect(args.env, options, args.episodes, args.workers, args.seed, args.noise, n_arms)
    import actors.single_arm as single_arm

    stand_in = bool(getattr(single_arm, "STAND_IN", False))  # the placeholder collector of this branch
    for arm, results in parts.items():
        for part in results:
            if [tuple(e) for e in part["layout"]] != [tuple(e) for e in layout]:
                raise RuntimeError("collection: the workers' observation layout differs from the env's")
            for o, a in zip(part["obs"], part["actions"], strict=True):
                episodes[arm].append((o, a))
                sources[arm]["collected"] += 1

    fit_cfg = FitConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, patience=args.patience,
                        seed=args.seed, loss=args.loss)
    models, summary = {}, {}
    for arm in range(n_arms):
        eps = episodes[arm]
        if len(eps) < 2:
            raise ValueError(f"episodes: arm{arm} has {len(eps)} episode(s); the held-out split needs at least 2")
        train_idx, val_idx = split_episodes(len(eps), args.val_fraction, args.seed + arm)
        train = transitions_from_episodes([eps[i] for i in train_idx])
        heldout = transitions_from_episodes([eps[i] for i in val_idx])
        model = ForwardModel(model_layout(layout, slices, (arm,), prior_dt=prior_dt))
        _say(
            f"fitting arm{arm}: {len(train)} training / {len(heldout)} held-out transitions "
            f"({len(train_idx)} / {len(val_idx)} episodes), inputs {', '.join(model.layout.obs_fields)} + its action"
            + (f"; constant-velocity prior over {prior_dt:g} s" if prior_dt else "")
        )
        res = fit_forward_model(model, train, heldout, fit_cfg, log=lambda m, arm=arm: _say(f"arm{arm} {m}"))
        _say(
            f"arm{arm}: held-out mean L2 error {res.model_error:.5f} vs no-change {res.baseline_error:.5f} "
            f"(ratio {res.model_error / res.baseline_error:.3f}; "
            + ", ".join(f"{k} {v['model_error']:.5f} vs {v['baseline_error']:.5f}" for k, v in res.by_field.items())
            + f"; {res.epochs} epochs, best {res.best_epoch}, {res.seconds:.1f} s)"
        )
        models[f"arm{arm}"] = model
        summary[f"arm{arm}"] = {
            "model_error": res.model_error,
            "baseline_error": res.baseline_error,
            "by_field": res.by_field,
            "episodes": {"train": len(train_idx), "heldout": len(val_idx), **sources[arm]},
            "transitions": {"train": len(train), "heldout": len(heldout)},
            "epochs": res.epochs,
            "best_epoch": res.best_epoch,
            "final_train_loss": res.train_loss[-1],
            "final_heldout_loss": res.val_loss[-1],
        }
    metadata = {
        "fields": {
            "object_fields": list(OBJECT_FIELDS),
            "object_context": list(OBJECT_CONTEXT),
            "arm_fields": list(ARM_FIELDS),
            "prior_dt": prior_dt,
        },
        "env_options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
        "seed": args.seed,
        "noise": args.noise,
        "episodes_per_arm": args.episodes,
        "from_hdf5": [str(p) for p in args.from_hdf5 or ()],
        "collector": "actors.single_arm.collect_single_arm_episodes" + (" (stand-in)" if stand_in else ""),
        "prior": args.prior,
        "fit": {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "patience": args.patience,
                "val_fraction": args.val_fraction, "loss": args.loss},
        "arms": summary,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    out = save_estimators(args.out, models, args.env, obs_dim, act_dim, layout, slices, metadata)
    _say(f"wrote {out}")
    record = {
        "model_error": {k: v["model_error"] for k, v in summary.items()},
        "baseline_error": {k: v["baseline_error"] for k, v in summary.items()},
        "ratio": {k: v["model_error"] / v["baseline_error"] if v["baseline_error"] > 0 else None for k, v in summary.items()},
        "by_field": {k: v["by_field"] for k, v in summary.items()},
        "episodes": {k: v["episodes"] for k, v in summary.items()},
        "transitions": {k: v["transitions"] for k, v in summary.items()},
        "env": args.env,
        "out": str(out),
        "collector": metadata["collector"],
        "wall_s": round(time.monotonic() - t0, 2),
    }
    print(json.dumps(_finite(record)), flush=True)
    return 0


def _finite(v):
    """NaN / inf become null (JSON has neither)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v
