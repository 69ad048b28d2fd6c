"""Recorded robosuite demonstrations (robosuite's HDF5 format) as episodes of our observation vectors.

robosuite's `collect_human_demonstrations.py` writes one file per session::

    data                      attrs: env (task name, e.g. "TwoArmLift"), env_info (JSON), date, time, ...
    data/demo_1/states        [T, 1 + nq + nv] flattened MuJoCo states, states[t] recorded before actions[t]
    data/demo_1/actions       [T, a] robosuite-ordered actions           attrs: model_file (the MJCF xml)
    ...

Each state is set into our environment's simulator (`RobosuiteGoalEnv.observation_from_state`: set_state_from_flattened
and an mj_forward) and read as our flat observation; the actions are reordered into our per-arm order. The last
action has no recorded next state and is dropped. Our own model (not the file's `model_file`) is used, so the file
must come from the same task and robots: a state of another size is an error. The actions are taken as recorded, so
they mean what our env's actions mean only if the demonstrations used the same controller and action frame
(osc_position, world frame by default; robosuite's own default frame is each robot's base).

Which arm acts in a demo: the group attribute ``acting_arm`` when present, else every arm whose action slice is
non-zero somewhere. Only single-arm demos feed the single-arm models; `read_demonstrations` returns the others too
(with all their acting arms), and the caller decides.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

ACTIVE_EPS = 1e-8  # an action entry above this (in absolute value) means the arm acts


def acting_arms(actions: np.ndarray, action_slices: list[slice]) -> tuple[int, ...]:
    """The arms whose action slice of `actions` [T, a] is non-zero at some step."""
    return tuple(i for i, sl in enumerate(action_slices) if np.any(np.abs(actions[:, sl]) > ACTIVE_EPS))


def read_demonstrations(path: str | Path, env: Any) -> list[dict]:
    """The demos of one robosuite HDF5 file replayed into `env` (a `RobosuiteGoalEnv` of the same task): per demo
    ``{"name", "obs" [T, o], "actions" [T-1, a] (ours), "arms" (acting arms)}``, float32. ValueError (naming
    ``from_hdf5``) for a file of another task or state size."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"from_hdf5: no file at {path}")
    out = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"from_hdf5: {path} has no 'data' group (not a robosuite demonstration file)")
        data = f["data"]
        task = data.attrs.get("env")
        task = task.decode() if isinstance(task, bytes) else task
        if task is not None and str(task) != env.task:
            raise ValueError(f"from_hdf5: {path} holds {task} demonstrations, not {env.task}")
        names = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        for name in names:
            grp = data[name]
            states = np.asarray(grp["states"][()], dtype=np.float64)
            rs_actions = np.asarray(grp["actions"][()], dtype=np.float64)
            if rs_actions.ndim != 2 or rs_actions.shape[1] != env.action_space.shape[0]:
                raise ValueError(
                    f"from_hdf5: {path}/{name}: actions of shape {rs_actions.shape}, but the env takes "
                    f"{env.action_space.shape[0]} (another controller?)"
                )
            n = min(len(states), len(rs_actions))
            if n < 2:
                continue
            try:
                obs = np.stack([env.observation_from_state(s) for s in states[:n]]).astype(np.float32)
            except ValueError as e:
                raise ValueError(f"from_hdf5: {path}/{name}: {e} (another task or robots?)") from None
            actions = env.action_from_robosuite(rs_actions[: n - 1]).astype(np.float32)
            if "acting_arm" in grp.attrs:
                arms = (int(grp.attrs["acting_arm"]),)
            else:
                arms = acting_arms(actions, env.action_slices)
            out.append({"name": name, "obs": obs, "actions": actions, "arms": arms})
    return out


def write_demonstrations(path: str | Path, env: Any, episodes: list[dict]) -> Path:
    """Write episodes in robosuite's format (for tests and for recording our own single-arm data): each episode is
    ``{"states": [T, s] flattened MuJoCo states, "actions": [T, a] ours}`` plus an optional ``acting_arm``."""
    import json

    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env"] = env.task
        data.attrs["env_info"] = json.dumps({"env_name": env.task})
        for i, ep in enumerate(episodes, start=1):
            grp = data.create_group(f"demo_{i}")
            grp.attrs["model_file"] = env.robosuite_env.sim.model.get_xml()
            grp.create_dataset("states", data=np.asarray(ep["states"], dtype=np.float64))
            grp.create_dataset("actions", data=env.robosuite_action(np.asarray(ep["actions"], dtype=np.float64)))
            if "acting_arm" in ep:
                grp.attrs["acting_arm"] = int(ep["acting_arm"])
    return path
