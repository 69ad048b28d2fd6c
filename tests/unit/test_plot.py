"""`coop plot`: synthetic run directories in, a fixed-size PNG with one curve per run (and the baseline) out."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from coop.plot_cmd import plot_runs
from learner.metrics import METRICS_COLUMNS


def _run_dir(
    root, name: str, evals: list[tuple[int, float]], seconds_per_step: float = 0.01, env: str = "FetchPush-v4"
):
    """A run directory with config.toml and a metrics.csv holding progress rows (no eval) between eval rows."""
    from common.config import SECTIONS, resolve, to_toml

    d = root / name
    d.mkdir()
    cfgs = resolve(list(SECTIONS), None, {"env": {"env": env}, "run": {"run_id": name}})
    (d / "config.toml").write_text(to_toml(cfgs))
    with open(d / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRICS_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for steps, success in evals:
            w.writerow({"wall_time_s": (steps - 50) * seconds_per_step, "env_steps": steps - 50, "eval_success": ""})
            w.writerow({"wall_time_s": steps * seconds_per_step, "env_steps": steps, "eval_success": success})
    return d


def _curves(fig):
    ax = fig.axes[0]
    solid = [ln for ln in ax.lines if ln.get_linestyle() == "-"]
    dashed = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    return ax, solid, dashed


def test_one_curve_per_run_with_the_eval_rows_only(tmp_path):
    a = _run_dir(tmp_path, "a", [(1000, 0.1), (2000, 0.4), (3000, 0.8)])
    b = _run_dir(tmp_path, "b", [(1000, 0.0), (2000, 0.2)])
    fig = plot_runs([a, b], labels=["two actors", "one actor"], random_baseline="0.05")
    ax, solid, dashed = _curves(fig)
    assert len(solid) == 2 and len(dashed) == 1
    np.testing.assert_allclose(solid[0].get_xdata(), [1000, 2000, 3000])
    np.testing.assert_allclose(solid[0].get_ydata(), [0.1, 0.4, 0.8])
    np.testing.assert_allclose(solid[1].get_ydata(), [0.0, 0.2])
    np.testing.assert_allclose(dashed[0].get_ydata(), [0.05, 0.05])
    assert [t.get_text() for t in ax.get_legend().get_texts()][:2] == ["two actors", "one actor"]
    assert ax.get_title() == "FetchPush-v4"
    assert ax.get_xlabel() == "env steps"


def test_random_baseline_auto_reads_random_baseline_json(tmp_path):
    a = _run_dir(tmp_path, "a", [(1000, 0.3)])
    b = _run_dir(tmp_path, "b", [(1000, 0.5)])
    (a / "random_baseline.json").write_text(json.dumps({"success_rate": 0.07, "episodes": 100}))
    _, solid, dashed = _curves(plot_runs([a, b]))
    assert len(solid) == 2 and len(dashed) == 1
    assert dashed[0].get_ydata()[0] == pytest.approx(0.07)
    _, _, dashed = _curves(plot_runs([a, b], random_baseline="none"))
    assert dashed == []


def test_time_axis_in_minutes_for_long_runs(tmp_path):
    a = _run_dir(tmp_path, "a", [(1000, 0.1), (100_000, 0.9)], seconds_per_step=0.03)  # 3000 s
    ax, solid, _ = _curves(plot_runs([a], x="time"))
    assert ax.get_xlabel() == "wall time (min)"
    np.testing.assert_allclose(solid[0].get_xdata(), [0.5, 50.0])


def test_cli_writes_png_of_the_fixed_pixel_size(tmp_path):
    import matplotlib.image as mpimg

    from coop.cli import main

    a = _run_dir(tmp_path, "a", [(1000, 0.1), (2000, 0.6)])
    b = _run_dir(tmp_path, "b", [(1000, 0.2), (2000, 0.3)])
    out = tmp_path / "plots" / "success.png"
    assert main(["plot", str(a), str(b), "--out", str(out), "--random-baseline", "0.1"]) == 0
    img = mpimg.imread(out)
    assert img.shape[:2] == (500, 800)
    # The size does not depend on the data.
    out2 = tmp_path / "one.png"
    assert main(["plot", str(a), "--out", str(out2), "--x", "time", "--labels", "run a"]) == 0
    assert mpimg.imread(out2).shape[:2] == (500, 800)


def test_errors_name_the_problem(tmp_path, capsys):
    from coop.cli import main

    a = _run_dir(tmp_path, "a", [(1000, 0.1)])
    with pytest.raises(ValueError, match="labels"):
        plot_runs([a], labels=["x", "y"])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["plot", str(empty), "--out", str(tmp_path / "x.png")]) == 1
    assert "metrics.csv" in capsys.readouterr().err


def test_flags_from_a_config_file(tmp_path):
    """Like every subcommand, `coop plot --config FILE` takes its flags from TOML; command-line flags win."""
    import matplotlib.image as mpimg

    from coop.cli import main

    a = _run_dir(tmp_path, "a", [(1000, 0.1), (2000, 0.6)])
    cfg = tmp_path / "plot.toml"
    cfg.write_text(f'run_dirs = ["{a}"]\n[plot]\nout = "{tmp_path / "cfg.png"}"\nwidth = 6\ndpi = 50\n')
    assert main(["plot", "--config", str(cfg)]) == 0
    assert mpimg.imread(tmp_path / "cfg.png").shape[:2] == (250, 300)
    assert main(["plot", "--config", str(cfg), "--dpi", "100"]) == 0
    assert mpimg.imread(tmp_path / "cfg.png").shape[:2] == (500, 600)
    cfg.write_text("colour = 1\n")
    with pytest.raises(SystemExit):
        main(["plot", str(a), "--out", str(tmp_path / "x.png"), "--config", str(cfg)])
