"""metrics.csv writing: the contract's columns, and appends that keep an older file's header."""

from __future__ import annotations

import csv

from learner.metrics import METRICS_COLUMNS, MetricsWriter, read_metrics


def test_new_file_has_every_column_and_empty_cells_for_missing_values(tmp_path):
    w = MetricsWriter(tmp_path, tensorboard=False)
    w.write({"env_steps": 100, "eval_success": None, "eval_robosuite_success": 0.25})
    w.close()
    with open(tmp_path / "metrics.csv", newline="") as fh:
        assert next(csv.reader(fh)) == METRICS_COLUMNS
    (row,) = read_metrics(tmp_path / "metrics.csv")
    assert row["env_steps"] == 100 and row["eval_success"] is None and row["eval_robosuite_success"] == 0.25


def test_append_keeps_an_older_header(tmp_path):
    old = METRICS_COLUMNS[:-1]  # a file written before the last column existed
    with open(tmp_path / "metrics.csv", "w", newline="") as fh:
        csv.writer(fh).writerow(old)
        csv.writer(fh).writerow(["1"] * len(old))
    w = MetricsWriter(tmp_path, tensorboard=False)
    w.write({"env_steps": 200, "eval_robosuite_success": 0.5})
    w.close()
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["env_steps"] for r in rows] == [1.0, 200.0]
    assert all(set(r) == set(old) for r in rows)  # no cell without a column, no shifted values
