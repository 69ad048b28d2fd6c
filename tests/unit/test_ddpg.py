from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.config import LearnerConfig
from common.messages import Weights
from common.normalizer import Normalizer
from common.policy import EpisodeNoise, NumpyPolicy, explore
from learner.ddpg import DDPG, actor_loss, critic_loss, soft_update, td_target
from learner.networks import Actor, Critic, resolve_precision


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


def _fit_fixed_batch(agent: DDPG, updates: int = 200) -> tuple[float, float]:
    """(first, last) critic loss of `updates` updates on one fixed random batch."""
    og, nog = torch.randn(64, 7), torch.randn(64, 7)
    a, r = torch.rand(64, 2) * 2 - 1, -torch.ones(64)
    first = agent.update(og, a, r, nog).critic_loss
    for _ in range(updates):
        last = agent.update(og, a, r, nog).critic_loss
    return first, last


def test_update_lowers_critic_loss_on_fixed_batch():
    torch.manual_seed(0)
    agent = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2), torch.device("cpu"))
    first, last = _fit_fixed_batch(agent)
    assert last < 0.1 * first
    before = [p.clone() for p in agent.critic_target.parameters()]
    agent.update_targets()
    assert any(not torch.equal(x, y) for x, y in zip(before, agent.critic_target.parameters(), strict=False))



def test_resumed_agent_keeps_its_configs_learning_rates_and_the_checkpoints_moments():
    torch.manual_seed(0)
    old = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, lr_actor=1e-3, lr_critic=1e-3), torch.device("cpu"))
    _fit_fixed_batch(old)
    new = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, lr_actor=3e-4, lr_critic=5e-4), torch.device("cpu"))
    changed = new.load_state_dict(old.state_dict())
    assert changed == ["lr_actor 0.001 (checkpoint) -> 0.0003 (config)",
                       "lr_critic 0.001 (checkpoint) -> 0.0005 (config)"]
    for opt, lr in ((new.actor_opt, 3e-4), (new.critic_opt, 5e-4)):
        assert opt.state_dict()["param_groups"][0]["lr"] == lr
    # the moments came from the checkpoint
    moments = lambda opt: [s["exp_avg"] for s in opt.state_dict()["state"].values()]  # noqa: E731
    assert all(torch.equal(a, b) for a, b in zip(moments(new.critic_opt), moments(old.critic_opt), strict=True))
    same = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2), torch.device("cpu"))
    assert same.load_state_dict(old.state_dict()) == []

def test_resolve_precision():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_precision("fp32", cpu) is None
    assert resolve_precision("bf16", cpu) is torch.bfloat16
    assert resolve_precision("auto", cpu, fast_bf16=True) is torch.bfloat16
    assert resolve_precision("auto", cpu, fast_bf16=False) is None  # emulated bfloat16 would be slower
    assert resolve_precision("auto", cuda, fast_bf16=True) is None
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("half", cpu)


def test_bf16_hidden_layers_keep_float32_outputs():
    torch.manual_seed(2)
    actor, critic = Actor(10, 3, 4, 256, 3), Critic(10, 3, 4, 256, 3)
    og, a = torch.randn(128, 13), torch.rand(128, 4) * 2 - 1
    with torch.no_grad():
        ref_pi, ref_q = actor(og), critic(og, a)
        actor.compute_dtype = critic.compute_dtype = torch.bfloat16
        pi, q = actor(og), critic(og, a)
    assert pi.dtype == q.dtype == torch.float32
    assert not torch.equal(pi, ref_pi)  # the hidden layers did run in bfloat16
    torch.testing.assert_close(pi, ref_pi, atol=0.02, rtol=0.0)
    torch.testing.assert_close(q, ref_q, atol=0.02, rtol=0.0)


def test_bf16_update_lowers_critic_loss_and_keeps_float32_weights():
    torch.manual_seed(0)
    agent = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, precision="bf16"), torch.device("cpu"))
    assert agent.compute_dtype is torch.bfloat16 and agent.actor_target.compute_dtype is torch.bfloat16
    first, last = _fit_fixed_batch(agent)
    assert last < 0.1 * first
    assert all(p.dtype == torch.float32 for p in [*agent.actor.parameters(), *agent.critic.parameters()])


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


def test_numpy_policy_normalises_as_the_learner_does_beyond_the_raw_clip():
    """The policy folds the raw clip (+-clip_obs) into the normalised one; inputs far outside it must still act as
    the learner's clip-then-normalise (learner.Learner._inputs) says."""
    torch.manual_seed(3)
    obs_dim, goal_dim = 6, 3
    actor = Actor(obs_dim, goal_dim, 2, 64, 2, max_action=1.0)
    on, gn = Normalizer(obs_dim), Normalizer(goal_dim)
    rng = np.random.default_rng(1)
    on.update(rng.normal(150.0, 80.0, size=(500, obs_dim)))  # a mean near clip_obs: the raw clip decides
    gn.update(rng.normal(0.0, 1e-4, size=(500, goal_dim)))  # a std at the normaliser's eps
    w = Weights.decode(Weights(1, actor.numpy_layers(), on.mean, on.std, gn.mean, gn.std, 1.0, 200.0, 5.0).encode())
    obs = rng.normal(150.0, 300.0, size=(256, obs_dim)).astype(np.float32)
    obs[:8] = [[1e6], [-1e6], [200.0], [-200.0], [199.9], [250.0], [0.0], [np.float32(3e38)]]
    goal = rng.normal(0.0, 0.05, size=(256, goal_dim)).astype(np.float32)
    ours = NumpyPolicy(w)(obs, goal)
    with torch.no_grad():
        x = np.concatenate([on.normalize(np.clip(obs, -200, 200)), gn.normalize(np.clip(goal, -200, 200))], -1)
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


def test_episode_noise_rows_are_independent_and_whole_rows_are_replaced():
    noise = EpisodeNoise(np.random.default_rng(3), 1000, 4, 3, noise_eps=0.2, random_eps=0.3, max_action=2.0)
    a = np.full((4, 3), 1.9, np.float32)
    u = np.stack([noise.apply(a, t) for t in range(1000)])  # [T, n, d]
    assert u.dtype == np.float32 and u.min() >= -2.0 and u.max() <= 2.0
    replaced = noise.pick[..., 0]
    assert abs(replaced.mean() - 0.3) < 0.02
    np.testing.assert_array_equal(u[replaced], noise.uniform[replaced])  # a random row is wholly uniform
    kept = u[~replaced]
    np.testing.assert_allclose(kept, np.clip(1.9 + noise.gauss[~replaced], -2.0, 2.0))
    assert abs(noise.gauss.std() - 0.4) < 0.01  # noise_eps x max_action
    assert not np.array_equal(u[0], u[1])


def test_actor_skips_the_policy_only_when_every_row_is_replaced():
    from types import SimpleNamespace

    from actors.actor import ActorProcess

    calls = []

    def policy(obs, goal):
        calls.append(obs.shape[0])
        return np.zeros((obs.shape[0], 3), np.float32)

    noise = EpisodeNoise(np.random.default_rng(5), 200, 2, 3, noise_eps=0.2, random_eps=0.3)
    me = SimpleNamespace(policy=policy)
    obs, goal = np.zeros((2, 5), np.float32), np.zeros((2, 2), np.float32)
    for t in range(200):
        a = ActorProcess.act(me, obs, goal, noise, t)
        np.testing.assert_array_equal(a, noise.apply(np.zeros((2, 3), np.float32), t))  # same actions either way
    assert len(calls) == int((~noise.pick[:, :, 0].all(axis=1)).sum())
    assert len(calls) < 200


# ------------------------------------------------------------------------------------- twin critics (clipped double Q)
def _constant(critic: Critic, value: float) -> None:
    """Make a critic output `value` everywhere (last layer: zero weights, bias `value`)."""
    last = [m for m in critic.net if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)


def test_clipped_double_q_takes_the_smaller_value():
    from learner.ddpg import clipped_double_q

    q1, q2 = torch.tensor([-1.0, -5.0, 2.0]), torch.tensor([-3.0, -4.0, 2.5])
    torch.testing.assert_close(clipped_double_q(q1, q2), torch.tensor([-3.0, -5.0, 2.0]))
    assert clipped_double_q(q1, None) is q1


def test_twin_critics_target_takes_the_smaller_target_critic():
    torch.manual_seed(0)
    cfg = LearnerConfig(hidden=16, layers=2, gamma=0.9)  # the return clip: [-10, 0]
    single = DDPG(4, 3, 2, 1.0, cfg, torch.device("cpu"))
    twin = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=16, layers=2, gamma=0.9, twin_critics=True), torch.device("cpu"))
    for agent in (single, twin):
        _constant(agent.critic_target, -4.0)
    _constant(twin.critic2_target, -8.0)
    r, nog = -torch.ones(5), torch.randn(5, 7)
    torch.testing.assert_close(single.target(r, nog), torch.full((5,), -1.0 + 0.9 * -4.0))
    torch.testing.assert_close(twin.target(r, nog), torch.full((5,), -1.0 + 0.9 * -8.0))
    _constant(twin.critic2_target, -3.0)  # the larger one now: the first critic's value is taken
    torch.testing.assert_close(twin.target(r, nog), torch.full((5,), -1.0 + 0.9 * -4.0))


def test_twin_critics_train_both_critics_and_no_target_network():
    torch.manual_seed(0)
    agent = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, twin_critics=True), torch.device("cpu"))
    assert not any(torch.equal(a, b) for a, b in zip(agent.critic.parameters(), agent.critic2.parameters(), strict=True)
                   if a.dim() == 2)  # initialised apart
    c2 = [p.clone() for p in agent.critic2.parameters()]
    t2 = [p.clone() for p in agent.critic2_target.parameters()]
    first, last = _fit_fixed_batch(agent, updates=100)
    assert last < 0.2 * first
    assert all(not p.requires_grad for p in agent.critic2_target.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(c2, agent.critic2.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(t2, agent.critic2_target.parameters(), strict=True))
    agent.update_targets()
    assert any(not torch.equal(a, b) for a, b in zip(t2, agent.critic2_target.parameters(), strict=True))


def test_twin_critics_checkpoint_round_trip_rates_and_mismatch():
    from learner.adam import learning_rate

    cfg = LearnerConfig(hidden=16, layers=2, twin_critics=True)
    a = DDPG(4, 3, 2, 1.0, cfg, torch.device("cpu"))
    _fit_fixed_batch(a, updates=3)
    b = DDPG(4, 3, 2, 1.0, cfg, torch.device("cpu"))
    assert b.load_state_dict(a.state_dict()) == []
    for x, y in zip(a.critic2.parameters(), b.critic2.parameters(), strict=True):
        torch.testing.assert_close(x, y)
    assert b.set_learning_rates(5e-4, 2e-4) == (1e-3, 1e-3)
    assert [learning_rate(o) for o in (b.actor_opt, *b.critic_opts())] == [5e-4, 2e-4, 2e-4]
    single = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=16, layers=2), torch.device("cpu"))
    with pytest.raises(ValueError, match="twin_critics: the checkpoint has two critics"):
        single.load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="twin_critics: the checkpoint has one critic"):
        b.load_state_dict(single.state_dict())
