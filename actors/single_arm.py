"""Scripted single-arm exploration on the robosuite tasks: data in which one arm touches, pushes, grasps and lifts
its side of the object while every other arm is held still (for forward models of the object's motion, e.g.
`coop pretrain-estimators`). numpy only, no torch.

`collect_single_arm_episodes(env_id, env_options, acting_arm, episodes, seed)` builds the env with every other arm
held and runs `SingleArmExplorer` for whole episodes. Each episode draws one of three modes:

* ``grasp`` (most episodes): reach to a point above the arm's own grasp point (read from the observation's
  ``arm{i}/eef_to_<target>``; for a pot handle moved along the bar as the grasped starts do), come down, close the
  gripper, then move the hand through a few random targets around and above where the object started (lifting,
  carrying and tilting one side); sometimes the gripper opens again on the way (a drop);
* ``push``: sweep the open or closed hand through the object's side at table height, towards random points;
* ``free``: random targets in the space above the table, random gripper commands (free motion, rare contact).

Every phase length and target is random; Gaussian noise is added to the acting arm's whole action, with a std
drawn per episode from U(0, `noise`) (some episodes clean, some very noisy), and the result is clipped. The stored
actions are the ones the env executed (held arms' slices exactly zero). Measured coverage: docs/robosuite.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.envs.robosuite_setup import handle_grasp_point

MODES = ("grasp", "push", "free")
MODE_PROBS = (0.6, 0.2, 0.2)
GAIN = 25.0  # action = clip(GAIN * (target - eef)): full speed (~1.2 cm a step) beyond 4 cm from the target
HOVER = (0.02, 0.05)  # grasp: approach this far above the grasp point before coming down
GRASP_JITTER_XY = 0.006  # grasp: std of the grasp point's x, y offset (m): some grasps miss, slip or close on an edge
GRASP_JITTER_Z = (-0.01, 0.005)  # ... and the range of its z offset
CLOSE_STEPS = (6, 12)  # from fully open the fingers need about 8 steps to close on a handle bar
REACH_STEPS = (8, 22)  # the approach to the hover point: the hand moves at most ~1.2 cm a step
DESCEND_STEPS = (6, 12)
REACH_TOL = 0.006  # an approach leg ends early once the hand is this close to its target
MOVE_TARGETS = (1, 4)  # grasp: how many random targets after closing
MOVE_STEPS = (8, 30)  # steps per random target
MOVE_RISE = (0.0, 0.25)  # grasp: targets this high above the grasp point
MOVE_XY = 0.10  # grasp / free: targets within +- this (x, y) of the start point
DROP_PROB = 0.15  # grasp: probability of opening the gripper on a move target after the first
PUSH_OFFSET = 0.08  # push: start this far outside the grasp point, then sweep through it


class SingleArmExplorer:
    """A scripted, noisy explorer for arm `acting_arm` of a robosuite goal env. Call loop::

        explorer = SingleArmExplorer(env.observation_layout(), env.action_slices, acting_arm, rng)
        obs, _ = env.reset()
        explorer.reset(obs["observation"])
        for t in range(horizon):
            obs, *_ = env.step(explorer(obs["observation"]))

    It writes only the acting arm's slice (position deltas, gripper; with `osc_pose` the rotation deltas get noise
    only); the other slices are zero. `mode`, `phase` and `episode_noise` say where it is (tests, statistics).
    """

    def __init__(
        self,
        layout: list[tuple[str, slice]],
        action_slices: list[slice],
        acting_arm: int,
        rng: np.random.Generator,
        noise: float = 0.2,
    ) -> None:
        if not 0 <= acting_arm < len(action_slices):
            raise ValueError(f"acting_arm: {acting_arm} out of range ({len(action_slices)} arms)")
        if noise < 0:
            raise ValueError(f"noise: must be >= 0, got {noise}")
        parts = dict(layout)
        prefix = f"arm{acting_arm}/eef_to_"
        targets = [name for name in parts if name.startswith(prefix)]
        if f"arm{acting_arm}/eef_pos" not in parts or len(targets) != 1:
            raise ValueError(f"layout: needs arm{acting_arm}/eef_pos and one {prefix}<target> entry")
        self._eef = parts[f"arm{acting_arm}/eef_pos"]
        self._to_target = parts[targets[0]]
        self._finger = parts[f"arm{acting_arm}/eef_rot6"]
        self._pot = (parts["pot/pos"], parts["pot/rot6"]) if "pot/pos" in parts else None
        arm = action_slices[acting_arm]
        self._act_dim = action_slices[-1].stop
        self._arm = arm
        self._pos = slice(arm.start, arm.start + 3)
        self._grip = arm.stop - 1
        self.rng = rng
        self.noise = float(noise)
        self.mode = "grasp"
        self.phase = "reach"
        self.episode_noise = self.noise
        self._plan: list[tuple[str, Any, float, int, float]] = []

    # ------------------------------------------------------------------ geometry read from the observation
    def grasp_point(self, obs: np.ndarray) -> np.ndarray:
        """The acting arm's grasp point: its target (``eef_pos + eef_to_<target>``); for a pot handle moved along
        the bar (`handle_grasp_point`) so the inner finger clears the handle's side bars."""
        eef = obs[self._eef].astype(np.float64)
        point = eef + obs[self._to_target]
        if self._pot is None:
            return point
        pos, rot6 = self._pot
        bar = obs[rot6].astype(np.float64).reshape(3, 2)[:, 0]
        finger = obs[self._finger].astype(np.float64).reshape(3, 2)[:, 0]
        return handle_grasp_point(point, obs[pos], bar, finger)

    # ------------------------------------------------------------------ episodes
    def reset(self, obs: np.ndarray) -> None:
        """Draw this episode's mode, noise level (`episode_noise` ~ U(0, noise)) and plan: a list of legs (phase,
        target, grip, steps, tol); a target is a fixed point, ("grasp", offset) (re-read from the observation every
        step) or None (no position command); a leg ends after its steps or once the hand is within tol of it."""
        rng = self.rng
        self.mode = MODES[int(rng.choice(len(MODES), p=MODE_PROBS))]
        self.episode_noise = float(rng.uniform(0.0, self.noise))
        start = self.grasp_point(obs)
        eef = obs[self._eef].astype(np.float64)
        legs: list[tuple[str, Any, float, int, float]] = []

        def steps(bounds: tuple[int, int]) -> int:
            return int(rng.integers(bounds[0], bounds[1] + 1))

        if self.mode == "grasp":
            jitter = np.array([*rng.normal(0.0, GRASP_JITTER_XY, 2), rng.uniform(*GRASP_JITTER_Z)])
            hover = [0.0, 0.0, rng.uniform(*HOVER)]
            legs.append(("reach", ("grasp", jitter + hover), -1.0, steps(REACH_STEPS), REACH_TOL))
            legs.append(("reach", ("grasp", jitter), -1.0, steps(DESCEND_STEPS), REACH_TOL))
            legs.append(("close", ("grasp", jitter), 1.0, steps(CLOSE_STEPS), 0.0))
            for k in range(steps(MOVE_TARGETS)):
                target = start + [*rng.uniform(-MOVE_XY, MOVE_XY, 2), rng.uniform(*MOVE_RISE)]
                grip = -1.0 if k > 0 and rng.uniform() < DROP_PROB else 1.0
                legs.append(("move", target, grip, steps(MOVE_STEPS), 0.0))
        elif self.mode == "push":
            angle = rng.uniform(0.0, 2.0 * np.pi)
            side = np.array([np.cos(angle), np.sin(angle), 0.0])
            height = rng.uniform(-0.01, 0.03)
            grip = float(rng.choice([-1.0, 1.0]))
            legs.append(("reach", start + PUSH_OFFSET * side + [0.0, 0.0, 0.06], grip, steps(REACH_STEPS), REACH_TOL))
            legs.append(("reach", start + PUSH_OFFSET * side + [0.0, 0.0, height], grip, steps(DESCEND_STEPS), REACH_TOL))
            legs.append(("move", start - PUSH_OFFSET * side + [0.0, 0.0, height], grip, steps(MOVE_STEPS), 0.0))
        else:
            for _ in range(steps((2, 5))):
                target = eef + [*rng.uniform(-MOVE_XY, MOVE_XY, 2), rng.uniform(-0.05, 0.15)]
                legs.append(("free", target, float(rng.uniform(-1.0, 1.0)), steps(MOVE_STEPS), 0.0))
        self._plan = legs
        self._leg, self._left = 0, legs[0][3]
        self.phase = legs[0][0]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The next action (float32, the env's full action size): the current leg's proportional move plus noise;
        once the plan is done the hand holds still (noise only) with the last gripper command."""
        if not self._plan:
            raise RuntimeError("SingleArmExplorer: reset(obs) before the first action")
        eef = obs[self._eef].astype(np.float64)
        while True:
            phase, target, grip, _, tol = self._plan[self._leg]
            if isinstance(target, tuple):  # ("grasp", offset): follow the grasp point as the object moves
                target = self.grasp_point(obs) + target[1]
            reached = tol > 0.0 and float(np.linalg.norm(target - eef)) <= tol
            if (self._left > 0 and not reached) or self._leg == len(self._plan) - 1:
                break
            self._leg += 1
            self._left = self._plan[self._leg][3]
        self.phase = phase if self._left > 0 else "hold"
        self._left -= 1
        action = np.zeros(self._act_dim, np.float64)
        if target is not None and self.phase != "hold":
            action[self._pos] = GAIN * (target - eef)
        action[self._grip] = grip
        action[self._arm] += self.rng.normal(0.0, self.episode_noise, self._arm.stop - self._arm.start)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def collect_single_arm_episodes(
    env_id: str,
    env_options: dict,
    acting_arm: int,
    episodes: int,
    seed: int,
    noise: float = 0.2,
) -> dict[str, Any]:
    """Run `episodes` episodes of `SingleArmExplorer` for `acting_arm` on robosuite `env_id` built with
    `env_options` and ``held_arms`` = every other arm (any ``held_arms`` in `env_options` is replaced).

    Returns ``obs`` [N, T+1, obs_dim] float32, ``actions`` [N, T, act_dim] float32 (the executed actions: clipped,
    held arms' slices exactly zero), ``achieved_goal`` [N, T+1, goal_dim] float32, ``layout`` (the env's
    observation layout as a list of (name, start, stop)) and ``action_slices`` (a list of (start, stop) per arm).
    Deterministic given (`seed`, `acting_arm`). A module-level function of plain arguments: callable in a worker
    process (e.g. `multiprocessing.Pool.starmap`)."""
    from common.envs import ROBOSUITE_PREFIX, make_env
    from common.envs.robosuite import arm_count

    if not env_id.startswith(ROBOSUITE_PREFIX):
        raise ValueError(f"env_id: single-arm exploration needs a robosuite task, got {env_id!r}")
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    options = dict(env_options)
    n_arms = arm_count(env_id[len(ROBOSUITE_PREFIX) :], options.get("robots"))
    if not 0 <= acting_arm < n_arms:
        raise ValueError(f"acting_arm: {acting_arm} out of range ({env_id} has {n_arms} arms)")
    options["held_arms"] = tuple(i for i in range(n_arms) if i != acting_arm)
    env = make_env(env_id, **options)
    try:
        u = env.unwrapped
        layout = u.observation_layout()
        horizon = int(u.horizon)
        reset_seq, explore_seq = np.random.SeedSequence([int(seed), int(acting_arm)]).spawn(2)
        reset_seeds = reset_seq.generate_state(episodes).tolist()
        rng = np.random.default_rng(explore_seq)
        explorer = SingleArmExplorer(layout, u.action_slices, acting_arm, rng, noise)
        obs_dim = env.observation_space["observation"].shape[0]
        goal_dim = env.observation_space["achieved_goal"].shape[0]
        obs = np.zeros((episodes, horizon + 1, obs_dim), np.float32)
        actions = np.zeros((episodes, horizon, env.action_space.shape[0]), np.float32)
        achieved = np.zeros((episodes, horizon + 1, goal_dim), np.float32)
        for n, reset_seed in enumerate(reset_seeds):
            ob, _ = env.reset(seed=int(reset_seed))
            obs[n, 0], achieved[n, 0] = ob["observation"], ob["achieved_goal"]
            explorer.reset(ob["observation"])
            for t in range(horizon):
                a = explorer(ob["observation"])
                actions[n, t] = u.executed_action(a)
                ob, *_ = env.step(a)
                obs[n, t + 1], achieved[n, t + 1] = ob["observation"], ob["achieved_goal"]
    finally:
        env.close()
    return {
        "obs": obs,
        "actions": actions,
        "achieved_goal": achieved,
        "layout": [(name, s.start, s.stop) for name, s in layout],
        "action_slices": [(s.start, s.stop) for s in u.action_slices],
    }
