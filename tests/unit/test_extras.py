"""A command whose extra is missing says so in one line and exits 2 (common/extras.py), checked with modules hidden."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from common.compat import tomllib
from common.extras import EXTRAS, MissingExtra, installed, require

REPO = Path(__file__).resolve().parents[2]


def hide(monkeypatch, *modules: str) -> None:
    """Make `modules` unimportable for this test, as in an install without their extra."""
    for module in modules:
        monkeypatch.setitem(sys.modules, module, None)


def test_require_names_the_extra_and_its_install_line(monkeypatch):
    hide(monkeypatch, "torch")
    assert not installed("torch")
    with pytest.raises(MissingExtra) as e:
        require("learner")
    assert str(e.value) == "needs the 'learner' extra (torch): pip install 'coop-rl[learner]'"
    assert (e.value.extra, e.value.module) == ("learner", "torch")


def test_require_checks_only_the_modules_named(monkeypatch):
    hide(monkeypatch, "h5py")
    require("tools", "json")  # present: no error
    with pytest.raises(MissingExtra, match=r"'tools' extra \(h5py\)"):
        require("tools", "json", "h5py")
    with pytest.raises(ValueError, match="extra: unknown extra 'gpu'"):
        require("gpu")


def test_extras_match_pyproject():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(EXTRAS) | {"all", "dev"} == set(extras)
    assert extras["all"] == [f"coop-rl[{','.join(EXTRAS)}]"]
    assert "coop-rl[all]" in extras["dev"]
    plain = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in plain if d.split(">")[0].split("=")[0] in ("torch", "tensorboard", "robosuite", "matplotlib")]


@pytest.mark.parametrize("argv, hidden, line", [
    (["learner", "--env", "FetchReach-v4"], "torch",
     "coop learner: needs the 'learner' extra (torch): pip install 'coop-rl[learner]'"),
    (["train", "--env", "FetchReach-v4"], "tensorboard",
     "coop train: needs the 'learner' extra (tensorboard): pip install 'coop-rl[learner]'"),
    (["actor", "--env", "robosuite:Lift"], "robosuite",
     "coop actor: needs the 'robosuite' extra (robosuite): pip install 'coop-rl[robosuite]'"),
    (["replay", "--env", "robosuite:TwoArmLift"], "numba",
     "coop replay: needs the 'robosuite' extra (numba): pip install 'coop-rl[robosuite]'"),
    (["plot", "RUN", "--out", "x.png"], "matplotlib",
     "coop plot: needs the 'tools' extra (matplotlib): pip install 'coop-rl[tools]'"),
    (["eval", "--checkpoint", "x.pt"], "torch",
     "coop eval: needs the 'learner' extra (torch): pip install 'coop-rl[learner]'"),
    (["eval", "--random", "--env", "FetchReach-v4", "--video", "x.mp4"], "imageio_ffmpeg",
     "coop eval: needs the 'tools' extra (imageio_ffmpeg): pip install 'coop-rl[tools]'"),
])
def test_a_command_without_its_extra_says_so_in_one_line(monkeypatch, capsys, argv, hidden, line):
    from coop.cli import main

    hide(monkeypatch, hidden)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert capsys.readouterr().err.splitlines() == [line]


def test_make_env_without_robosuite(monkeypatch):
    from common.envs import make_env

    hide(monkeypatch, "robosuite")
    with pytest.raises(MissingExtra, match="'robosuite' extra"):
        make_env("robosuite:Lift")


def test_the_actor_and_replay_roles_import_no_extra():
    """What `coop actor` and `coop replay` import on a Fetch task, with every extra's modules unimportable (the
    install itself: tests/e2e/test_actor_only_install.py)."""
    import subprocess

    # imageio is a dependency of gymnasium-robotics too (its Fetch envs import it), so the plain install has it
    blocked = [m for modules in EXTRAS.values() for m in modules if m != "imageio"]
    code = (
        "import sys\n"
        f"for m in {blocked!r}: sys.modules[m] = None\n"
        "import coop.cli, coop.components, actors.actor, replay_server.server, replay_server.service\n"
        "from coop.cli import require_extras, _resolve, build_parser\n"
        "for role in ('actor', 'replay'):\n"
        "    require_extras(role, _resolve(build_parser().parse_args([role, '--env', 'FetchReach-v4'])))\n"
        "from common.envs import make_env\n"
        "env = make_env('FetchReach-v4'); env.reset(seed=0); env.step(env.action_space.sample()); env.close()\n"
        "print('ok')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 0 and p.stdout.split() == ["ok"], p.stderr[-3000:]
