from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.config import LearnerConfig
from common.messages import Weights
from common.normalizer import Normalizer
from common.policy import NumpyPolicy, explore
from learner.ddpg import DDPG, actor_loss, critic_loss, soft_update, td_target
from learner.networks import Actor


def test_td_target_hand_checked():
    r = torch.tensor([-1.0, 0.0, -1.0, 0.0])
    q_next = torch.tensor([-10.0, -10.0, -60.0, 5.0])
    y = td_target(r, q_next, gamma=0.98, clip_return=50.0)
    # -1 - 9.8 = -10.8; 0 - 9.8 = -9.8; -1 - 58.8 clipped to -50; 0 + 4.9 clipped to 0
    torch.testing.assert_close(y, torch.tensor([-10.8, -9.8, -50.0, 0.0]))


def test_losses_hand_checked():
    q = torch.tensor([-1.0, -3.0])
    y = torch.tensor([-2.0, -1.0])
    assert critic_loss(q, y).item() == pytest.approx((1 + 4) / 2)
    pi = torch.tensor([[0.5, -1.0], [0.0, 1.0]])
    # -mean(q_pi) + l2 * mean((pi / 2)^2) = 2 + 1.0 * (0.0625 + 0.25 + 0 + 0.25) / 4
    assert actor_loss(torch.tensor([-1.0, -3.0]), pi, 1.0, 2.0).item() == pytest.approx(2 + 0.5625 / 4)


def test_soft_update():
    a, b = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        a.weight.fill_(1.0)
        b.weight.fill_(3.0)
    soft_update(a, b, polyak=0.95)
    torch.testing.assert_close(a.weight, torch.full((1, 2), 0.95 * 1.0 + 0.05 * 3.0))


def test_update_lowers_critic_loss_on_fixed_batch():
    torch.manual_seed(0)
    agent = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2), torch.device("cpu"))
    og, nog = torch.randn(64, 7), torch.randn(64, 7)
    a, r = torch.rand(64, 2) * 2 - 1, -torch.ones(64)
    first = agent.update(og, a, r, nog).critic_loss
    for _ in range(200):
        last = agent.update(og, a, r, nog).critic_loss
    assert last < 0.1 * first
    before = [p.clone() for p in agent.critic_target.parameters()]
    agent.update_targets()
    assert any(not torch.equal(x, y) for x, y in zip(before, agent.critic_target.parameters(), strict=False))


def test_numpy_policy_matches_torch_actor():
    torch.manual_seed(1)
    obs_dim, goal_dim, act_dim = 10, 3, 4
    actor = Actor(obs_dim, goal_dim, act_dim, 256, 3, max_action=1.0)
    on, gn = Normalizer(obs_dim), Normalizer(goal_dim)
    rng = np.random.default_rng(0)
    on.update(rng.normal(2.0, 3.0, size=(500, obs_dim)))
    gn.update(rng.normal(-1.0, 0.5, size=(500, goal_dim)))
    w = Weights(1, actor.numpy_layers(), on.mean, on.std, gn.mean, gn.std, 1.0, 200.0, 5.0)
    w = Weights.decode(w.encode())  # through the wire, as actors get it
    obs = rng.normal(2.0, 3.0, size=(64, obs_dim)).astype(np.float32)
    goal = rng.normal(-1.0, 0.5, size=(64, goal_dim)).astype(np.float32)
    ours = NumpyPolicy(w)(obs, goal)
    with torch.no_grad():
        x = np.concatenate([on.normalize(obs), gn.normalize(goal)], -1)
        ref = actor(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_explore_bounds_and_random_share():
    rng = np.random.default_rng(0)
    a = np.zeros((20000, 4), np.float32)
    u = explore(a, rng, noise_eps=0.2, random_eps=0.3)
    assert u.min() >= -1 and u.max() <= 1
    # noise-only rows stay small; about 30% of rows are uniform (|u| > 0.8 somewhere is rare under noise 0.2)
    big = (np.abs(u) > 0.8).any(axis=1).mean()
    assert abs(big - 0.3 * (1 - 0.8**4)) < 0.02
    assert np.array_equal(explore(a[:5], rng, 0.0, 0.0), a[:5])
