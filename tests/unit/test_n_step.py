"""n-step returns (LearnerConfig.n_step): the replay server sums the HER-relabelled rewards of up to n steps and sends
gamma^n' with each row; the learner's TD target bootstraps with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import ConfigError, LearnerConfig, ReplayConfig
from common.messages import Batches, BatchRequest, MessageError, ReplayStatus, pack_array
from common.validation import check_batches
from learner.batch_source import InProcessBatchSource, _split
from learner.ddpg import DDPG, td_target
from replay_server.her import n_step_returns, sample_her_batch
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward

G = 0.9


def _step_reward(ag, goal):
    """A reward that says which step it was computed at: -(achieved goal's step index) (make_episodes encodes t)."""
    return -ag[..., 1].astype(np.float32)


def test_n_step_returns_hand_checked_and_truncated_at_the_episode_s_end():
    eps = make_episodes(2, 10)
    ep, t = np.array([0, 1, 0]), np.array([2, 8, 9])
    goal = np.zeros((3, 3), np.float32)
    ret, steps = n_step_returns(eps.achieved_goal, ep, t, goal, 3, G, _step_reward)
    assert steps.tolist() == [3, 2, 1]  # T - t steps are left near the end
    # rewards at achieved_goal[t + i + 1] = -(t + i + 1)
    np.testing.assert_allclose(ret, [-(3 + G * 4 + G * G * 5), -(9 + G * 10), -10.0], rtol=1e-6)


def test_the_sampled_n_step_batch_bootstraps_from_the_observation_n_steps_on_with_its_discount():
    eps = make_episodes(4, 10)
    eps.obs[:, :, 0] = np.arange(11)[None, :]  # obs encodes t
    b = sample_her_batch(eps.obs, eps.achieved_goal, eps.desired_goal, eps.actions, 4, 256, 4, _step_reward,
                         np.random.default_rng(0), n_step=3, gamma=G)
    steps = np.minimum(3, 10 - b.t)
    assert np.array_equal(b.next_obs[:, 0], b.t + steps) and np.array_equal(b.obs[:, 0], b.t)
    np.testing.assert_allclose(b.discounts, G ** steps, rtol=1e-6)
    want, _ = n_step_returns(eps.achieved_goal, b.episode_idx, b.t, b.goal, 3, G, _step_reward)
    np.testing.assert_array_equal(b.rewards, want)
    # the goals are HER's, drawn as for one-step batches (same RNG draws): only rewards, next_obs, discounts differ
    one = sample_her_batch(eps.obs, eps.achieved_goal, eps.desired_goal, eps.actions, 4, 256, 4, _step_reward,
                           np.random.default_rng(0))
    assert one.discounts is None and np.array_equal(one.goal, b.goal) and np.array_equal(one.t, b.t)
    assert np.array_equal(one.next_obs[:, 0], one.t + 1)


def test_the_service_serves_n_step_batches_only_to_who_asks(tiny_spec):
    svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=10, samples_per_insert=0.0), sparse_reward())
    svc.insert(make_episodes(3, tiny_spec.horizon))
    assert svc.sample(16, 2, timeout=0.01).discounts is None
    got = svc.sample(16, 2, timeout=0.01, n_step=3, gamma=0.98)
    assert got.discounts.shape == (2, 16)
    assert np.isclose(got.discounts[..., None], [0.98, 0.98**2, 0.98**3]).any(axis=-1).all()  # gamma^n', n' <= 3
    check_batches(got, tiny_spec, 16, 2, 1e4)
    parts = _split(got)
    assert all(np.array_equal(p[0]["discounts"], got.discounts[i]) for i, p in enumerate(parts))
    src = InProcessBatchSource(svc, 8, **LearnerConfig(n_step=3).request_extras())
    batch, _ = src.next_batch(0.01)
    assert batch["discounts"].shape == (8,) and (batch["discounts"] <= 0.98 + 1e-6).all()


def test_the_wire_carries_the_request_and_the_discounts_and_refuses_bad_ones():
    req = BatchRequest.decode(BatchRequest(256, 2, 0, 3, 0.98).encode())
    assert (req.n_step, req.gamma) == (3, 0.98)
    assert BatchRequest.decode(BatchRequest(256, 2).encode()).n_step == 1  # absent: one-step
    import msgpack

    from common.messages import _encode

    def raw(**o):
        return _encode("batch_request", {"batch_size": 8, "n_batches": 1, **o})

    for bad, reason in (({"n_step": 17, "gamma": 0.9}, "n_step.range"), ({"n_step": 0}, "n_step.range"),
                        ({"n_step": 3}, "gamma.missing"), ({"n_step": 3, "gamma": 1.0}, "gamma.range"),
                        ({"n_step": 3, "gamma": "x"}, "gamma.type")):
        with pytest.raises(MessageError) as e:
            BatchRequest.decode(raw(**bad))
        assert e.value.reason == reason, (bad, e.value.reason)
    z = np.zeros
    b = Batches(z((2, 4, 4), np.float32), z((2, 4, 3), np.float32), z((2, 4, 2), np.float32), z((2, 4), np.float32),
                z((2, 4, 4), np.float32), ReplayStatus(), discounts=np.full((2, 4), 0.9, np.float32))
    back = Batches.decode(b.encode())
    assert np.array_equal(back.discounts, b.discounts)
    with pytest.raises(MessageError, match="discounts"):  # a shape that is not the rewards'
        body = msgpack.unpackb(b.encode())
        body.pop("type", None)
        body.pop("v", None)
        body["discounts"] = pack_array(np.full((2, 3), 0.9, np.float32))
        Batches.decode(_encode("batches", body))


def test_validation_refuses_discounts_outside_zero_one(tiny_spec):
    z = np.zeros
    for bad in (0.0, 1.5, np.nan, -0.5):
        d = np.full((1, 4), 0.9, np.float32)
        d[0, 2] = bad
        b = Batches(z((1, 4, 4), np.float32), z((1, 4, 3), np.float32), z((1, 4, 2), np.float32),
                    z((1, 4), np.float32), z((1, 4, 4), np.float32), ReplayStatus(), discounts=d)
        with pytest.raises(MessageError) as e:
            check_batches(b, tiny_spec, 4, 1, 1e4)
        assert e.value.reason == "discounts.range"


def test_the_td_target_uses_each_row_s_discount():
    r, q = torch.tensor([-1.0, -2.71, 0.0]), torch.tensor([-10.0, -10.0, -10.0])
    d = torch.tensor([0.98, 0.98**3, 0.98**2])
    torch.testing.assert_close(td_target(r, q, d, 50.0), r + d * q)
    torch.manual_seed(0)
    agent = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=16, layers=1), torch.device("cpu"))
    nog = torch.randn(3, 7)
    with torch.no_grad():
        q_next = agent.critic_target(nog, agent.actor_target(nog))
    torch.testing.assert_close(agent.target(r, nog, d), torch.clamp(r + d * q_next, -50.0, 0.0))
    torch.testing.assert_close(agent.target(r, nog), torch.clamp(r + 0.98 * q_next, -50.0, 0.0))


def test_n_step_config_limits():
    LearnerConfig(n_step=3).validate()
    for bad in (0, 17):
        with pytest.raises(ConfigError, match="n_step"):
            LearnerConfig(n_step=bad).validate()
    with pytest.raises(ConfigError, match="n_step"):
        LearnerConfig(n_step=3, synergy="est.pt").validate()
    assert LearnerConfig(n_step=3, gamma=0.9).request_extras() == {"norm_rows": 0, "n_step": 3, "gamma": 0.9}
