"""`coop eval` as a real process: a checkpoint from a tiny real run, a playable mp4, the random baseline."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(300)

COOP = [sys.executable, "-m", "coop"]


def _coop(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([*COOP, *args], capture_output=True, text=True, timeout=timeout, env=env)


def _last_json(proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A checkpoint written by a real (tiny) two-process training run on FetchReach."""
    d = tmp_path_factory.mktemp("eval") / "reach"
    proc = _coop(
        "train",
        "--two-process",
        "--env",
        "FetchReach-v4",
        "--total-env-steps",
        "300",
        "--eval-every",
        "100000",
        "--eval-episodes",
        "1",
        "--log-every-s",
        "2",
        "--run-dir",
        str(d),
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (d / "checkpoints" / "latest.pt").exists()
    return d


def test_eval_checkpoint_prints_json_last(run_dir):
    out = _last_json(_coop("eval", "--run-dir", str(run_dir), "--episodes", "3", "--seed", "5"))
    assert out["episodes"] == 3 and out["policy"] == "checkpoint" and out["env"] == "FetchReach-v4"
    assert 0.0 <= out["ci_low"] <= out["success_rate"] <= out["ci_high"] <= 1.0
    assert out["successes"] == round(out["success_rate"] * 3)
    assert out["policy_version"] >= 1 and out["checkpoint_env_steps"] >= 300
    assert -50.0 <= out["mean_return"] <= 0.0


def test_eval_video_has_one_frame_per_step_plus_reset(run_dir, tmp_path, offscreen_gl):
    import imageio.v2 as imageio

    video = tmp_path / "reach.mp4"
    proc = _coop("eval", "--checkpoint", str(run_dir / "checkpoints" / "latest.pt"), "--episodes", "2", "--horizon", "10",
                 "--video", str(video), "--fps", "10", "--frames", str(tmp_path / "strip.png"))
    out = _last_json(proc)
    # the GL contexts are freed before exit (no "Exception ignored ... OSMesaDestroyContext" at interpreter teardown)
    assert "Exception ignored" not in proc.stderr, proc.stderr[-2000:]
    strip = imageio.imread(tmp_path / "strip.png")
    assert strip.shape == (480, 5 * 480, 3)
    expected = 2 * (10 + 1)
    assert out["frames"] == expected and out["horizon"] == 10 and out["fps"] == 10
    with imageio.get_reader(str(video)) as reader:
        meta = reader.get_meta_data()
        frames = [f for f in reader]
    assert len(frames) == expected
    assert frames[0].shape == (480, 480, 3) and frames[0].dtype.name == "uint8"
    assert meta["fps"] == pytest.approx(10.0) and meta["codec"] == "h264"
    assert frames[0].std() > 5  # a rendered scene, not a blank frame


def test_random_baseline_json_feeds_the_plot(run_dir):
    from coop.plot_cmd import plot_runs

    out = _last_json(_coop("eval", "--random", "--run-dir", str(run_dir), "--episodes", "5", "--out-json"))
    assert out["policy"] == "random" and out["episodes"] == 5 and out["env"] == "FetchReach-v4"
    assert out["ci_low"] <= out["success_rate"] <= out["ci_high"]
    saved = json.loads((run_dir / "random_baseline.json").read_text())
    assert saved == out
    dashed = [ln for ln in plot_runs([run_dir]).axes[0].lines if ln.get_linestyle() == "--"]
    assert len(dashed) == 1 and dashed[0].get_ydata()[0] == pytest.approx(out["success_rate"])


def test_random_with_env_needs_no_run(tmp_path):
    path = tmp_path / "baseline.json"
    out = _last_json(_coop("eval", "--random", "--env", "FetchReach-v4", "--episodes", "4", "--out-json", str(path)))
    assert out["episodes"] == 4 and json.loads(path.read_text())["success_rate"] == out["success_rate"]
    assert sum(out["outcomes"].values()) == 4 and out["outcomes"]["success"] == out["successes"]


def test_eval_errors_name_the_problem(tmp_path):
    proc = _coop("eval", "--run-dir", str(tmp_path))
    assert proc.returncode == 1 and "checkpoint" in proc.stderr
    proc = _coop("eval", "--random")
    assert proc.returncode == 1 and "env" in proc.stderr


def test_eval_frames_without_gl_is_one_line_not_a_traceback(tmp_path):
    """No usable off-screen GL backend (here: an invalid MUJOCO_GL, as a machine without the library gets an unusable
    one): `coop eval --frames` exits 1 with one line that says what is missing and how to fix it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "no-such-backend"}
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run(
        [*COOP, "eval", "--random", "--env", "FetchReach-v4", "--episodes", "1", "--frames", str(tmp_path / "f.png")],
        capture_output=True, text=True, timeout=120, env=env,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("coop eval: error: off-screen rendering: MUJOCO_GL=no-such-backend cannot make a GL")
    assert "MUJOCO_GL to egl, osmesa or glfw" in lines[0]
    assert not (tmp_path / "f.png").exists()


def test_eval_camera_is_checked(tmp_path, offscreen_gl):
    proc = _coop("eval", "--random", "--env", "FetchReach-v4", "--episodes", "1", "--horizon", "2",
                 "--frames", str(tmp_path / "f.png"), "--camera", "no-such-camera")
    assert proc.returncode == 1 and "camera: 'no-such-camera' is not a camera of FetchReach-v4" in proc.stderr
    assert "Traceback" not in proc.stderr
    out = _last_json(_coop("eval", "--random", "--env", "FetchReach-v4", "--episodes", "1", "--horizon", "2",
                           "--frames", str(tmp_path / "g.png"), "--camera", "external_camera_0"))
    assert out["episodes"] == 1 and (tmp_path / "g.png").exists()
