"""The learner with the synergy reward on: batches from an in-process replay service of TwoArmLift-shaped synthetic
episodes, untrained estimators, a few updates; the metrics columns, the TD clip range, and a checkpoint that resumes."""

from __future__ import annotations

import csv
import threading

import pytest
import torch

from common.config import ConfigError, ZenohConfig, resolve
from common.envs import EnvSpec
from common.transport import open_session
from learner.batch_source import InProcessBatchSource
from learner.learner import Learner
from learner.metrics import read_metrics
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward
from tests.synergy_fixtures import ACT_DIM, ENV, GOAL_DIM, OBS_DIM, write_estimators

SPEC = EnvSpec(obs_dim=OBS_DIM, goal_dim=GOAL_DIM, act_dim=ACT_DIM, horizon=10, max_action=1.0)
SYNERGY_COLUMNS = ("synergy_reward_mean", "synergy_reward_std", "synergy_bonus_mean", "synergy_scale", "f_joint_loss")


def _cfgs(estimators: str, **learner):
    toml = {
        "run": {"total_env_steps": 1000, "log_every_s": 60.0},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 10, "samples_per_insert": 0.0},
        "learner": {"hidden": 32, "layers": 2, "batch_size": 32, "target_update_every": 2, "publish_every": 2,
                    "synergy": estimators, "synergy_weight": 0.1, **learner},
    }
    return resolve(["run", "env", "zenoh", "replay", "learner"], None, toml)


@pytest.fixture
def source():
    cfgs = _cfgs("")
    service = ReplayService(SPEC, cfgs["replay"], sparse_reward(), seed=0)
    service.insert(make_episodes(8, SPEC.horizon, OBS_DIM, GOAL_DIM, ACT_DIM, seed=1))
    yield InProcessBatchSource(service, 32)
    service.close()


def _train(learner: Learner, source: InProcessBatchSource, updates: int) -> None:
    for _ in range(updates):
        got = source.next_batch(timeout=5.0)
        assert got is not None
        learner.train_step(got[0])


def test_learner_with_synergy_trains_logs_and_resumes(tmp_path, source):
    est = str(write_estimators(tmp_path / "est.pt"))
    run_dir = tmp_path / "run"
    with open_session(ZenohConfig()) as session:
        learner = Learner(_cfgs(est, synergy_gradient=True), SPEC, source, session, "syn", run_dir, threading.Event())
        try:
            assert learner.agent.clip_return == pytest.approx((-50.0, 0.1 * 5.0 / 0.02))  # lambda * clip / (1 - gamma)
            joint_before = [p.clone() for p in learner.synergy.f_joint.parameters()]
            _train(learner, source, 6)
            assert any(not torch.equal(a, b) for a, b in zip(joint_before, learner.synergy.f_joint.parameters(), strict=True))
            learner._row(learner.env_steps, learner.policy_version, None)
            learner.save_checkpoint()
            saved = {k: v.clone() for k, v in learner.synergy.f_joint.state_dict().items()}
            scale, moments = learner.synergy.scale, learner.synergy.in_moments.count
        finally:
            learner.close()
        assert moments == 6 * 32 and scale > 0
        with open(run_dir / "metrics.csv", newline="") as fh:
            assert set(SYNERGY_COLUMNS) <= set(next(csv.reader(fh)))
        row = read_metrics(run_dir / "metrics.csv")[-1]
        assert all(row[c] is not None for c in SYNERGY_COLUMNS), row
        # 6 batches of 32 different transitions: the rewards vary (a constant reward is a broken synergy term) and the
        # joint model, fresh from its initialisation, has a positive, finite error
        assert row["synergy_reward_mean"] > 0 and row["synergy_reward_std"] > 0
        assert 0 < row["f_joint_loss"] < float("inf")
        assert any(p.name.startswith("events") for p in (run_dir / "tb").iterdir())
        ck = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)
        assert ck["synergy"]["reward"] == "joint" and "f_joint" in ck["synergy"] and "opt" in ck["synergy"]

        resumed = Learner(_cfgs(est, synergy_gradient=True, resume=True), SPEC, source, session, "syn", run_dir,
                          threading.Event())
        try:
            for k, v in resumed.synergy.f_joint.state_dict().items():
                assert torch.equal(v, saved[k]), k
            assert resumed.synergy.scale == pytest.approx(scale) and resumed.synergy.in_moments.count == moments
            assert resumed.synergy.opt.state_dict()["state"]  # Adam's moments came back too
            assert resumed.updates == 6
            _train(resumed, source, 2)
            assert resumed.synergy.in_moments.count == moments + 2 * 32
        finally:
            resumed.close()


def test_learner_without_synergy_leaves_the_columns_empty_and_the_clip_unchanged(tmp_path, source):
    with open_session(ZenohConfig()) as session:
        learner = Learner(_cfgs(""), SPEC, source, session, "plain", tmp_path, threading.Event())
        try:
            assert learner.synergy is None and learner.agent.clip_return == pytest.approx((-50.0, 0.0))
            _train(learner, source, 2)
            learner._row(learner.env_steps, learner.policy_version, None)
            learner.save_checkpoint()
        finally:
            learner.close()
    row = read_metrics(tmp_path / "metrics.csv")[-1]
    assert all(row[c] is None for c in SYNERGY_COLUMNS)
    assert torch.load(tmp_path / "checkpoints" / "latest.pt", weights_only=True)["synergy"] is None


def test_learner_refuses_an_estimator_file_of_another_size(tmp_path, source):
    est = str(write_estimators(tmp_path / "est.pt", obs_dim=OBS_DIM + 1))
    with open_session(ZenohConfig()) as session, pytest.raises(ConfigError, match="^synergy: .*102/8.*101/8"):
        Learner(_cfgs(est), SPEC, source, session, "bad", tmp_path, threading.Event())


def test_annealed_lambda_reaches_the_rewards_and_the_metrics(tmp_path, source):
    """--synergy-anneal-start/-steps: the bonus added to the rewards (and the synergy_weight column) follows the run's
    env steps: full lambda before the start, half halfway, none after the end; so does the TD clip's upper end."""
    est = str(write_estimators(tmp_path / "est.pt"))
    cfgs = _cfgs(est, synergy_anneal_start=1000, synergy_anneal_steps=2000)
    with open_session(ZenohConfig()) as session:
        learner = Learner(cfgs, SPEC, source, session, "anneal", tmp_path, threading.Event())
        try:
            assert learner.agent.clip_return == pytest.approx((-50.0, 0.1 * 5.0 / 0.02))
            seen, clips = [], []
            for env_steps in (500, 2000, 3500):
                learner.steps.offset += env_steps - learner.env_steps
                assert learner.env_steps == env_steps
                learner.synergy_tally.take(None, None)  # the tally starts over
                _train(learner, source, 2)
                bonus = [b for *_, b, _loss in learner.synergy_tally.rows]
                learner._row(learner.env_steps, learner.policy_version, None)
                seen.append((read_metrics(tmp_path / "metrics.csv")[-1]["synergy_weight"], bonus))
                clips.append(learner.agent.clip_return)
        finally:
            learner.close()
    assert [w for w, _ in seen] == pytest.approx([0.1, 0.05, 0.0])
    # the TD clip follows the lambda in effect: lambda * clip / (1 - gamma) above, then none once annealed away
    assert clips == [pytest.approx((-50.0, 25.0)), pytest.approx((-50.0, 12.5)), pytest.approx((-50.0, 0.0))]
    assert all(b > 0 for b in seen[0][1]) and all(b == 0.0 for b in seen[2][1])


def test_twin_critics_with_synergy_train_checkpoint_and_resume(tmp_path, source):
    """--twin-critics in the learner: both critics trained by train_step (with the synergy reward's mixed rewards),
    both in the checkpoint and back on resume; a resume without the flag is refused with the field named."""
    est = str(write_estimators(tmp_path / "est.pt"))
    run_dir = tmp_path / "run"
    with open_session(ZenohConfig()) as session:
        learner = Learner(_cfgs(est, twin_critics=True), SPEC, source, session, "twin", run_dir, threading.Event())
        try:
            before = [p.clone() for p in learner.agent.critic2.parameters()]
            _train(learner, source, 6)
            assert any(not torch.equal(a, b) for a, b in zip(before, learner.agent.critic2.parameters(), strict=True))
            learner.save_checkpoint()
            saved = {k: v.clone() for k, v in learner.agent.critic2.state_dict().items()}
        finally:
            learner.close()
        resumed = Learner(_cfgs(est, twin_critics=True, resume=True), SPEC, source, session, "twin", run_dir,
                          threading.Event())
        try:
            for k, v in resumed.agent.critic2.state_dict().items():
                torch.testing.assert_close(v, saved[k])
        finally:
            resumed.close()
        with pytest.raises(ValueError, match="twin_critics: the checkpoint has two critics"):
            Learner(_cfgs(est, resume=True), SPEC, source, session, "twin", run_dir, threading.Event())
