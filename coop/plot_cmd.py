"""`coop plot`: success rate against env steps (or wall time), one curve per run, from each run's metrics.csv.

    coop plot runs/push-a runs/push-b --out push.png --labels "2 actors" "4 actors"
    coop plot runs/push-a --out push_time.png --x time --random-baseline 0.07

A dashed horizontal line marks the random policy's success rate: `--random-baseline RATE`, or (the default, `auto`)
the `success_rate` of each run directory's `random_baseline.json` (written by `coop eval --random --run-dir DIR
--out-json`); `--random-baseline none` leaves it out. The figure has a fixed size (`--width` x `--height` inches at
`--dpi`), so the PNG's pixel size does not depend on the data.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HELP = "Plot success rate against env steps (or wall time), one curve per run directory."

X_COLUMNS = {"steps": "env_steps", "time": "wall_time_s"}


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("plot", help=HELP, description=HELP)
    p.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="Run directories (each with a metrics.csv).")
    p.add_argument("--out", metavar="FILE.png", help="Image to write (format from the suffix); required.")
    p.add_argument(
        "--x", choices=sorted(X_COLUMNS), default="steps", help="x axis: env steps or wall time (default: steps)."
    )
    p.add_argument("--y", default="eval_success", help="metrics.csv column to plot (default: eval_success).")
    p.add_argument("--labels", nargs="+", help="One legend label per run (default: the run directory's name).")
    p.add_argument(
        "--random-baseline",
        default="auto",
        metavar="RATE|auto|none",
        help="Random-policy success rate to draw dashed; auto: each run's random_baseline.json (default: auto).",
    )
    p.add_argument("--title", help="Figure title (default: the environment id(s) of the runs).")
    p.add_argument("--width", type=float, default=8.0, help="Figure width in inches (default: 8).")
    p.add_argument("--height", type=float, default=5.0, help="Figure height in inches (default: 5).")
    p.add_argument("--dpi", type=int, default=100, help="Dots per inch (default: 100, so 800x500 pixels).")
    return p


def read_random_baseline(run_dir: str | Path) -> float | None:
    """The success rate in RUN_DIR/random_baseline.json, or None when there is none."""
    path = Path(run_dir) / "random_baseline.json"
    if not path.exists():
        return None
    try:
        rate = json.loads(path.read_text())["success_rate"]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"random-baseline: {path} has no readable success_rate ({e})") from None
    return None if rate is None else float(rate)


def _run_env(run_dir: Path) -> str | None:
    try:
        from coop.tool_flags import read_run_config

        return read_run_config(str(run_dir))["env"].env
    except (FileNotFoundError, ValueError):
        return None


def _curve(rows: list[dict], x_col: str, y_col: str) -> tuple[list[float], list[float]]:
    pts = sorted(
        (r[x_col], r[y_col])
        for r in rows
        if r.get(x_col) is not None and r.get(y_col) is not None and math.isfinite(r[y_col])
    )
    return [p[0] for p in pts], [p[1] for p in pts]


def plot_runs(
    run_dirs: list[str | Path],
    x: str = "steps",
    y: str = "eval_success",
    labels: list[str] | None = None,
    random_baseline: str | float | None = "auto",
    title: str | None = None,
    size: tuple[float, float] = (8.0, 5.0),
    dpi: int = 100,
):
    """The figure (matplotlib, Agg): one line per run with data, then one dashed line per random baseline."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from learner.metrics import read_metrics

    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"labels: {len(labels)} label(s) for {len(run_dirs)} run(s)")
    if x not in X_COLUMNS:
        raise ValueError(f"x: must be one of {', '.join(sorted(X_COLUMNS))}, got {x!r}")
    x_col = X_COLUMNS[x]
    dirs = [Path(d) for d in run_dirs]
    curves = []
    for i, d in enumerate(dirs):
        path = d / "metrics.csv"
        if not path.exists():
            raise FileNotFoundError(f"run-dir: no metrics.csv in {d}")
        rows = read_metrics(path)
        if rows and y not in rows[0]:
            raise ValueError(f"y: {path} has no column {y!r}")
        xs, ys = _curve(rows, x_col, y)
        if not xs:
            print(f"[plot] warning: {d} has no {y} values yet", file=sys.stderr, flush=True)
        curves.append((labels[i] if labels else (d.name or str(d)), xs, ys))

    # Minutes or hours on the time axis once seconds get unreadable.
    x_scale, x_label = 1.0, "env steps"
    if x == "time":
        longest = max((max(xs) for _, xs, _ in curves if xs), default=0.0)
        x_scale, unit = (3600.0, "h") if longest > 3 * 3600 else (60.0, "min") if longest > 600 else (1.0, "s")
        x_label = f"wall time ({unit})"

    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot()
    colours = {}
    for label, xs, ys in curves:
        if not xs:
            continue
        (line,) = ax.plot([v / x_scale for v in xs], ys, marker="o", markersize=3, linewidth=1.5, label=label)
        colours[label] = line.get_color()

    if random_baseline not in (None, "none", "auto"):
        rate = float(random_baseline)
        ax.axhline(rate, linestyle="--", color="0.4", linewidth=1.2, label=f"random policy ({rate:.2f})")
    elif random_baseline == "auto":
        seen: set[float] = set()
        for (label, _, _), d in zip(curves, dirs, strict=True):
            rate = read_random_baseline(d)
            if rate is None or rate in seen:
                continue
            seen.add(rate)
            tag = "random policy" if len(dirs) == 1 else f"random policy, {label}"
            ax.axhline(
                rate,
                linestyle="--",
                color=colours.get(label, "0.4"),
                alpha=0.7,
                linewidth=1.2,
                label=f"{tag} ({rate:.2f})",
            )

    if title is None:
        envs = sorted({e for e in (_run_env(d) for d in dirs) if e})
        title = ", ".join(envs) if envs else ""
    is_rate = y.endswith("success")
    ax.set_title(title)
    ax.set_xlabel(x_label)
    ax.set_ylabel("success rate" if y == "eval_success" else y.replace("_", " "))
    if is_rate:
        ax.set_ylim(-0.02, 1.02)
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.legend(loc="best", fontsize="small")
    if x == "steps":
        from matplotlib.ticker import EngFormatter

        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 200k, 1.5M
    if ax.lines:
        ax.set_xlim(left=0)
    fig.tight_layout()
    return fig


def run(args: argparse.Namespace) -> int:
    from common.extras import require

    if not args.run_dirs or not args.out:
        raise ValueError("give one RUN_DIR or more and --out FILE.png")
    require("tools", "matplotlib")
    fig = plot_runs(
        args.run_dirs,
        x=args.x,
        y=args.y,
        labels=args.labels,
        random_baseline=args.random_baseline,
        title=args.title,
        size=(args.width, args.height),
        dpi=args.dpi,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=args.dpi)
    n = sum(1 for line in fig.axes[0].lines if line.get_linestyle() != "--")
    print(f"[plot] {n} curve(s) -> {out}", flush=True)
    return 0
