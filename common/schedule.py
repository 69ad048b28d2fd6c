"""A run's recipe schedule: settings that change at given env steps (a fine-tuning phase, fewer grasped starts).

`--schedule "326k: noise_eps=0.1, random_eps=0.1, lr_actor=5e-4, lr_critic=5e-4; 400k: grasp_start_prob=0.2"`:
phases separated by ';', each `ENV_STEPS: key=value, ...`. A phase's settings hold from its env step on and carry
into the later phases (the second phase above keeps the first's noise and learning rates). The env steps are the
run's (the learner's count, which the actors read from the weights it publishes), so every component of a run,
restarted or resumed, is in the same phase at the same point of the run.

Pure functions: parsing (a ConfigError that names the phase and the key) and the settings in effect at an env step.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

# key -> (the component that applies it, its check)
SCHEDULE_KEYS: dict[str, tuple[str, str]] = {
    "noise_eps": ("actor", ">= 0"),
    "random_eps": ("actor", "in [0, 1]"),
    "grasp_start_prob": ("actor", "in [0, 1]"),
    "lr_actor": ("learner", "> 0"),
    "lr_critic": ("learner", "> 0"),
}

MAX_SCHEDULE_STEPS = 1 << 53


class ScheduleError(ValueError):
    """The schedule text is malformed; the message names the phase and the key."""


@dataclass(frozen=True)
class Phase:
    at_env_steps: int
    settings: tuple[tuple[str, float], ...]  # (key, value) in the order written


def _steps(text: str, where: str) -> int:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*", text)
    if m is None:
        raise ScheduleError(f"schedule: {where}: env steps {text.strip()!r} is not a number (e.g. 326000 or 326k)")
    value = float(m.group(1)) * {"": 1, "k": 1_000, "m": 1_000_000}[m.group(2).lower()]
    if value != int(value) or value > MAX_SCHEDULE_STEPS:
        raise ScheduleError(f"schedule: {where}: env steps {text.strip()!r} is not a whole number of env steps")
    return int(value)


def _check(key: str, value: float, where: str) -> None:
    check = SCHEDULE_KEYS[key][1]
    ok = math.isfinite(value) and {
        ">= 0": value >= 0.0,
        "> 0": value > 0.0,
        "in [0, 1]": 0.0 <= value <= 1.0,
    }[check]
    if not ok:
        raise ScheduleError(f"schedule: {where}: {key} must be {check}, got {value:g}")


def parse_schedule(text: str) -> tuple[Phase, ...]:
    """The phases of a schedule text, in order of env steps (which must rise strictly). Empty text: no phases."""
    phases: list[Phase] = []
    parts = [p for p in text.split(";") if p.strip()]
    for i, part in enumerate(parts):
        where = f"phase {i + 1} ({part.strip()!r})"
        if ":" not in part:
            raise ScheduleError(f"schedule: {where}: expected 'ENV_STEPS: key=value, ...'")
        head, body = part.split(":", 1)
        at = _steps(head, where)
        if phases and at <= phases[-1].at_env_steps:
            raise ScheduleError(
                f"schedule: {where}: starts at {at} env steps, not after phase {i} ({phases[-1].at_env_steps})"
            )
        settings: dict[str, float] = {}
        for item in (s for s in body.split(",") if s.strip()):
            if "=" not in item:
                raise ScheduleError(f"schedule: {where}: expected key=value, got {item.strip()!r}")
            key, raw = (s.strip() for s in item.split("=", 1))
            key = key.replace("-", "_")
            if key not in SCHEDULE_KEYS:
                raise ScheduleError(
                    f"schedule: {where}: unknown key {key!r} (one of {', '.join(SCHEDULE_KEYS)})"
                )
            if key in settings:
                raise ScheduleError(f"schedule: {where}: {key} given twice")
            try:
                value = float(raw)
            except ValueError:
                raise ScheduleError(f"schedule: {where}: {key}={raw!r} is not a number") from None
            _check(key, value, where)
            settings[key] = value
        if not settings:
            raise ScheduleError(f"schedule: {where}: no settings")
        phases.append(Phase(at, tuple(settings.items())))
    return tuple(phases)


def phase_at(phases: tuple[Phase, ...], env_steps: int) -> int:
    """How many phases have begun at `env_steps` (0: none; the base config holds)."""
    return sum(1 for p in phases if p.at_env_steps <= env_steps)


def settings_at(phases: tuple[Phase, ...], env_steps: int, component: str | None = None) -> dict[str, float]:
    """The settings that the phases begun at `env_steps` put in effect (later phases win), for one component
    ('actor' | 'learner') or all. Keys no phase has set yet are absent: the base config's values hold for them."""
    out: dict[str, float] = {}
    for p in phases[: phase_at(phases, env_steps)]:
        for key, value in p.settings:
            if component is None or SCHEDULE_KEYS[key][0] == component:
                out[key] = value
    return out


def keys_used(phases: tuple[Phase, ...]) -> set[str]:
    return {key for p in phases for key, _ in p.settings}


def describe_change(before: dict[str, float], after: dict[str, float], base: dict[str, float]) -> str:
    """'noise_eps 0.2 -> 0.1, lr_actor 0.001 -> 0.0005' for the keys whose effective value changed (a key absent
    from a settings dict has its base value)."""
    keys = [k for k in SCHEDULE_KEYS if k in before or k in after]
    bits = []
    for k in keys:
        old, new = before.get(k, base.get(k)), after.get(k, base.get(k))
        if old != new:
            bits.append(f"{k} {old:g} -> {new:g}")
    return ", ".join(bits)


class ScheduleFollower:
    """One component's way through the phases: `step(env_steps)` returns None while the phase holds, else
    (phase, its settings for `component`, the change as a line, the env step the phase began at). `base` is the
    component's config values of the keys a phase may set (`describe_change`'s base)."""

    def __init__(self, phases: tuple[Phase, ...], component: str, base: dict[str, float]) -> None:
        self.phases, self.component, self.base = phases, component, base
        self.phase = 0  # phases applied so far
        self.settings: dict[str, float] = {}

    def step(self, env_steps: int) -> tuple[int, dict[str, float], str, int] | None:
        phase = phase_at(self.phases, env_steps)
        if phase == self.phase:
            return None
        self.phase = phase
        new = settings_at(self.phases, env_steps, self.component)
        change = describe_change(self.settings, new, self.base)
        self.settings = new
        return phase, new, change, (self.phases[phase - 1].at_env_steps if phase else 0)

    def effective(self) -> dict[str, float]:
        """The base values with the current phase's settings over them."""
        return {**self.base, **self.settings}
