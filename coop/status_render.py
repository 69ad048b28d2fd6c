"""`coop status`'s picture of a snapshot (`StatusBoard.snapshot()`): rich tables, or plain ASCII when not a tty."""

from __future__ import annotations

import math
from typing import Any

from coop.status_board import finite_or_none


def _of(part: Any, whole: Any) -> str:
    """'part / whole' of two counters, '-' when a component does not report them."""
    return "-" if part is None or whole is None else f"{_f(part)} / {_f(whole)}"


def _f(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return format(v, spec)
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


def _rate(v: Any) -> str:
    return "-" if finite_or_none(v) is None else f"{v:,.0f}" if v >= 100 else f"{v:.1f}"


def _alive(v: Any) -> str:
    return "?" if v is None else "yes" if v else "gone"


def _waiting(what: Any, seconds: Any) -> str:
    """The learner's `waiting_for` ('replay' for so many seconds), '-' when it waits for nothing."""
    if not what:
        return "-"
    sec = finite_or_none(seconds)
    return f"{what} {sec:.0f} s" if sec is not None else str(what)




def _holding(actors: list[dict[str, Any]]) -> str:
    """', N episodes held, M dropped': what the actors keep (or lost) while no replay server is alive."""
    held = sum(int(finite_or_none(a.get("episodes_held")) or 0) for a in actors)
    dropped = sum(int(finite_or_none(a.get("episodes_dropped")) or 0) for a in actors)
    return (f", {held:,} episodes held" if held else "") + (f", {dropped:,} dropped" if dropped else "")


def _flow(a: dict[str, Any]) -> str:
    if a.get("waiting_for_replay"):
        return "none"  # no replay server alive: the actor holds its episodes (paused once the hold is full)
    return "-" if a.get("insert_allowed") is None else "open" if a["insert_allowed"] else "held"


def render(snap: dict[str, Any], ascii_only: bool = False):
    """The snapshot as rich renderables: a heading, learner and replay side by side, then one row per actor.
    Sized for an 80-column terminal."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    bx = box.ASCII if ascii_only else box.SIMPLE_HEAD
    lv, rv = snap["learner"], snap["replay"]
    steps, total = finite_or_none(lv.get("env_steps")), finite_or_none(lv.get("total_env_steps"))
    head = f"run {snap['run_id']}"
    if steps is not None:
        head += f"  env steps {int(steps):,}" + (f" / {int(total):,} ({100 * steps / total:.0f}%)" if total else "")
    if finite_or_none(lv.get("wall_time_s")) is not None:
        sec = int(lv["wall_time_s"])
        head += f"  wall {sec // 3600}:{sec % 3600 // 60:02d}:{sec % 60:02d}"
    if snap.get("restarts") is not None:
        head += f"  restarts {snap['restarts']}"

    def pairs(title: str, rows: list[tuple[str, str]]) -> Table:
        t = Table(title=title, title_justify="left", box=bx, show_header=False, padding=(0, 1))
        t.add_column("what", style="dim")
        t.add_column("value", justify="right")
        for k, v in rows:
            t.add_row(k, v)
        return t

    learner_rows = [("alive", _alive(lv["alive"]))]
    if lv["seen"]:
        learner_rows += [
            ("updates", _f(lv.get("updates"))),
            ("updates/s", _rate(lv.get("updates_per_s"))),
            ("env steps/s", _rate(lv.get("env_steps_per_s"))),
            ("policy version", _f(lv.get("policy_version"))),
            ("eval success", _f(lv.get("eval_success"), ".2f")),
            ("critic loss", _f(lv.get("critic_loss"), ".3g")),
            ("actor loss", _f(lv.get("actor_loss"), ".3g")),
            ("device", _f(lv.get("device"))),
            ("waiting for", _waiting(lv.get("waiting_for"), lv.get("waiting_s"))),
            ("batches via shm", _of(lv.get("batch_replies_via_shm"), lv.get("batch_replies"))),
            ("stats age s", _f(lv.get("age_s"), ".1f")),
        ]
    replay_rows = [("alive", _alive(rv["alive"]))]
    if rv["seen"]:
        mib = finite_or_none(rv.get("bytes"))
        ins = rv.get("recent_insert_rate") if rv.get("recent_insert_rate") is not None else rv.get("insert_rate")
        smp = rv.get("recent_sample_rate") if rv.get("recent_sample_rate") is not None else rv.get("sample_rate")
        replay_rows += [
            ("size", f"{_f(rv.get('size'))} / {_f(rv.get('capacity'))}"),
            ("MiB", "-" if mib is None else f"{mib / 2**20:,.1f}"),
            ("inserts/s", _rate(ins)),
            ("samples/s", _rate(smp)),
            ("samples/insert", _f(rv.get("samples_per_insert"), ".1f")),
            ("insert allowed", _f(rv.get("insert_allowed"))),
            ("rejected", _f(rv.get("rejected"))),
            ("policy lag", f"{_f(rv.get('policy_lag_mean'), '.1f')} / {_f(rv.get('policy_lag_max'))}"),
            ("train success", _f(rv.get("train_success"), ".2f")),
            ("episodes via shm", _of(rv.get("episodes_via_shm"), rv.get("episode_messages"))),
        ]
        if rv.get("snapshots") is not None:  # snapshots on: how fresh the one on disk is
            replay_rows.append(("snapshot age s", _f(rv.get("snapshot_age_s"), ".0f")))
        replay_rows.append(("stats age s", _f(rv.get("age_s"), ".1f")))
    side = Table.grid(padding=(0, 3))
    side.add_row(pairs("learner", learner_rows), pairs("replay", replay_rows))

    t_a = Table(
        title=f"actors ({snap['actors_alive']} alive{_holding(snap['actors'])})",
        title_justify="left",
        box=bx,
        padding=(0, 1),
        collapse_padding=True,
        pad_edge=False,
    )
    for col in ("actor", "alive", "steps", "steps/s", "episodes", "policy", "lag", "success", "flow", "age s"):
        t_a.add_column(col, justify="right", no_wrap=True)
    for a in snap["actors"]:
        sps = a.get("recent_env_steps_per_s", a.get("env_steps_per_s"))
        cells = [
            a["ident"],
            _alive(a["alive"]),
            _f(a.get("env_steps")),
            _rate(sps),
            _f(a.get("episodes")),
            _f(a.get("policy_version")),
            _f(a.get("policy_lag")),
            _f(a.get("success"), ".2f"),
            _flow(a),
            _f(a.get("age_s"), ".1f"),
        ]
        t_a.add_row(*cells)
    parts = [Text(head, style="bold"), side, t_a]
    for a in snap["actors"]:  # an actor refusing every learner's weights for its clock (issue 29): say it, not a count
        behind = finite_or_none(a.get("clock_behind_s"))
        if behind is not None:
            parts.append(Text(f"actor {a['ident']}: refuses the learner's weights, whose incarnation starts {behind:.0f} s "
                              "past its clock: its host's clock is behind (check NTP)", style="bold red"))
    if snap.get("rejections"):
        t_r = Table(title="rejected messages", title_justify="left", box=bx, padding=(0, 1), pad_edge=False)
        for col, just in (("component", "left"), ("message.reason", "left"), ("count", "right")):
            t_r.add_column(col, justify=just, no_wrap=True)
        for r in snap["rejections"]:
            t_r.add_row(r["component"], r["reason"], _f(r["count"]))
        parts.append(t_r)
    return Group(*parts)
