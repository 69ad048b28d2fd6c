"""`coop eval`: evaluate a checkpoint's deterministic policy (or a uniformly random one), optionally filming it.

    coop eval --run-dir runs/reach --episodes 50
    coop eval --checkpoint runs/reach/checkpoints/latest.pt --episodes 1 --video reach.mp4
    coop eval --random --env FetchPush-v4 --episodes 100
    coop eval --random --run-dir runs/push --out-json          # -> runs/push/random_baseline.json, read by coop plot

Episodes are the same as the learner's evaluation: no exploration noise, success read from ``info["is_success"]`` at
each episode's last step, episode i reset with seed ``--seed + i``. The last line printed is one JSON object with
``success_rate``, ``episodes``, ``successes``, ``mean_return`` and the 95% Wilson interval ``ci_low``, ``ci_high``,
plus ``<flag>_rate`` for each other boolean in the last step's info (robosuite: ``robosuite_success_rate``, the share
of episodes that pass robosuite's own success check, e.g. the cube lifted for Lift), and ``outcomes``: episodes per
way they ended (``success``, ``reached_then_lost``, ``moved_not_reached``, ``not_moved``; `common.evaluation.
episode_outcome`), so a failing policy shows whether it never touched the object or dropped it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path


class RenderingUnavailable(RuntimeError):
    """--video/--frames on a machine where MuJoCo cannot make an off-screen GL context (the message says why)."""


HELP = "Evaluate a checkpoint (or a random policy) for N deterministic episodes; optionally write an mp4."


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("eval", help=HELP, description=HELP)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--run-dir", help="Run directory: evaluates RUN_DIR/checkpoints/latest.pt.")
    src.add_argument("--checkpoint", help="Checkpoint file (.pt) written by the learner.")
    p.add_argument("--episodes", type=int, default=20, help="Episodes to run (default: 20).")
    p.add_argument("--seed", type=int, default=0, help="Episode i is reset with seed SEED + i (default: 0).")
    p.add_argument("--env", help="Environment id (default: the checkpoint's, or the run directory's config.toml).")
    p.add_argument("--horizon", type=int, default=0, help="Episode length override in steps (0: the env's default).")
    p.add_argument("--random", action="store_true", help="Uniformly random actions instead of a policy (baseline).")
    p.add_argument("--robosuite-step", choices=("fast", "native"), default=None,
                   help="robosuite envs: the fast step or robosuite's own (default: the run's or checkpoint's, else fast).")
    p.add_argument("--video", metavar="FILE.mp4", help="Render off-screen and write every episode to this mp4.")
    p.add_argument(
        "--camera",
        help="Model camera to film from (robosuite: tableview (default), frontview, agentview, sideview, birdview, ...; "
        "Fetch: default gymnasium's free camera, or head_camera_rgb, external_camera_0, ...).",
    )
    p.add_argument("--fps", type=float, default=0.0, help="Video frame rate (default: the env's render_fps).")
    p.add_argument("--frames", metavar="FILE.png",
                   help="Render off-screen and write a strip of 5 evenly spaced frames of the first episode (gallery).")
    p.add_argument(
        "--out-json",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="Also write the result JSON to FILE (without FILE: RUN_DIR/random_baseline.json with --random, "
        "RUN_DIR/eval.json otherwise).",
    )
    return p


def _checkpoint_path(args: argparse.Namespace) -> Path | None:
    if args.checkpoint:
        path = Path(args.checkpoint)
    elif args.run_dir:
        path = Path(args.run_dir) / "checkpoints" / "latest.pt"
    else:
        return None
    if not path.exists():
        raise FileNotFoundError(f"checkpoint: no file at {path}")
    return path


def _env_from_run_dir(run_dir: str | None) -> tuple[str | None, dict]:
    if not run_dir:
        return None, {}
    from coop.tool_flags import read_run_config

    env_cfg = read_run_config(run_dir)["env"]
    return env_cfg.env, env_cfg.env_options()


def _open_video(path: Path, fps: float):
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    # Fetch renders 480x480 and robosuite 256x256: both multiples of the codec's 16-pixel blocks, so no resizing.
    return imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=16)


def write_frame_strip(path: Path, frames: list, n: int = 5) -> None:
    """Tile `n` evenly spaced frames (first to last) side by side into one PNG."""
    import imageio.v2 as imageio
    import numpy as np

    picks = np.linspace(0, len(frames) - 1, n).round().astype(int)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, np.concatenate([frames[i] for i in picks], axis=1))


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from common.extras import require

    if args.episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {args.episodes}")
    if not args.random:
        require("learner", "torch")  # checkpoints are torch files (--random needs no torch)
    if args.video or args.frames:
        require("tools", "imageio", "imageio_ffmpeg")
    render = bool(args.video or args.frames)
    if render:
        from common.envs.rendering import offscreen_gl_problem, release_gl, rendering_env

        # MuJoCo picks its GL backend at import time, so this must precede any simulator import.
        os.environ.update(rendering_env())
        problem = offscreen_gl_problem()
        if problem is not None:
            raise RenderingUnavailable(problem)

    ckpt = None if args.random else _checkpoint_path(args)
    if not args.random and ckpt is None:
        raise ValueError("give --run-dir or --checkpoint (or --random with --env)")
    policy, meta = None, {}
    if ckpt is not None:
        from common.policy import NumpyPolicy
        from learner.policy_files import weights_from_checkpoint

        weights, state = weights_from_checkpoint(ckpt)
        policy = NumpyPolicy(weights)
        ck_env, options = state["env"], dict(state.get("env_options") or {})
        meta = {
            "checkpoint": str(ckpt),
            "policy_version": int(state["policy_version"]),
            "checkpoint_env_steps": int(state.get("env_steps", 0)),
        }
    else:
        ck_env, options = _env_from_run_dir(args.run_dir)
    env_id = args.env or ck_env
    if not env_id:
        raise ValueError("env: give --env (or --run-dir of a run) to know which environment to evaluate")
    if env_id != ck_env:
        options = {}  # the checkpoint's options (robots, horizon, ...) belong to its own environment
    if args.horizon:
        options["horizon"] = args.horizon
    if args.robosuite_step is not None:
        if not env_id.startswith("robosuite:"):
            raise ValueError(f"robosuite_step: only robosuite environments have a robosuite step, not {env_id}")
        options["robosuite_step"] = args.robosuite_step
    if render:
        options["render_mode"] = "rgb_array"
        if args.camera:
            options["render_camera"] = args.camera
    elif args.camera:
        raise ValueError("camera: only with --video or --frames")

    from common.envs import env_spec, make_env
    from common.evaluation import OUTCOMES, EvalResult, run_episodes

    out_json = _out_json_path(args) if args.out_json is not None else None
    env = make_env(env_id, **options)
    video = None
    step_path = getattr(env, "robosuite_step", None)  # robosuite envs: "fast" or "native"
    try:
        spec = env_spec(env)
        if policy is not None:
            in_dim = policy.weights.layers[0][0].shape[1]
            out_dim = policy.weights.layers[-1][0].shape[0]
            if in_dim != spec.obs_dim + spec.goal_dim or out_dim != spec.act_dim:
                raise ValueError(
                    f"env: {env_id} has obs {spec.obs_dim} + goal {spec.goal_dim} -> act {spec.act_dim}, but the "
                    f"checkpoint's policy maps {in_dim} -> {out_dim} (trained on {ck_env})"
                )
        what = "random policy" if policy is None else f"{ckpt} (policy_version {meta['policy_version']})"
        print(
            f"[eval] {what} on {env_id}: {args.episodes} episode(s) of {spec.horizon} steps, seed {args.seed}",
            flush=True,
        )
        fps = args.fps or float(env.metadata.get("render_fps", 25))
        if args.video:
            video = _open_video(Path(args.video), fps)
        rng = np.random.default_rng(args.seed)
        successes, returns, n_frames, flags, outcomes = 0, [], 0, {}, {}
        t0 = time.monotonic()
        for i in range(args.episodes):
            # One episode per call keeps at most one episode's frames in memory; the shared rng and seed + i make
            # it the same as a single call over all episodes.
            res = run_episodes(env, policy, 1, seed=args.seed + i, render=render, rng=rng)
            if i == 0 and args.frames:
                write_frame_strip(Path(args.frames), res.frames)
                print(f"[eval] wrote a strip of the first episode's frames to {args.frames}", flush=True)
            successes += res.successes
            returns.append(res.mean_return)
            for key, n in res.flag_counts.items():
                flags[key] = flags.get(key, 0) + n
            for key, n in res.outcomes.items():
                outcomes[key] = outcomes.get(key, 0) + n
            for frame in res.frames if video is not None else ():
                video.append_data(frame)
                n_frames += 1
            print(
                f"[eval] episode {i + 1}/{args.episodes}: success={res.successes} return={res.mean_return:.1f}",
                flush=True,
            )
    finally:
        if video is not None:
            video.close()
        env.close()
        if render:
            release_gl(env)

    total = EvalResult(args.episodes, successes, float(np.mean(returns)), flag_counts=flags)
    lo, hi = total.wilson_interval()
    out = {
        "success_rate": total.success_rate,
        "episodes": total.episodes,
        "successes": total.successes,
        "mean_return": total.mean_return,
        "std_return": float(np.std(returns)),
        "ci_low": lo,
        "ci_high": hi,
        # rate of each other boolean flag in the last step's info, e.g. robosuite's own success check
        **{f"{key}_rate": total.flag_rate(key) for key in sorted(flags)},
        # why episodes ended as they did (common/evaluation.py, episode_outcome)
        "outcomes": {key: outcomes.get(key, 0) for key in OUTCOMES},
        "env": env_id,
        "policy": "random" if policy is None else "checkpoint",
        **meta,
        "seed": args.seed,
        "horizon": spec.horizon,
        **({"robosuite_step": step_path} if step_path else {}),
        "wall_s": round(time.monotonic() - t0, 3),
    }
    if args.video:
        out.update(video=str(args.video), frames=n_frames, fps=fps)
        print(f"[eval] wrote {n_frames} frames at {fps:g} fps to {args.video}", flush=True)
    print(
        f"[eval] success rate {total.success_rate:.3f} ({successes}/{total.episodes}), 95% CI [{lo:.3f}, {hi:.3f}], "
        f"mean return {total.mean_return:.2f}",
        flush=True,
    )
    print("[eval] outcomes: " + ", ".join(f"{key} {outcomes.get(key, 0)}" for key in OUTCOMES), flush=True)
    out = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"[eval] wrote {out_json}", flush=True)
    print(json.dumps(out), flush=True)
    return 0


def _out_json_path(args: argparse.Namespace) -> Path:
    if args.out_json:
        return Path(args.out_json)
    if not args.run_dir:
        raise ValueError("out-json: give a FILE, or --run-dir for the default RUN_DIR/random_baseline.json")
    return Path(args.run_dir) / ("random_baseline.json" if args.random else "eval.json")
