"""The actor's cheaper steps. LearnerConfig.policy_delay, TD3's delayed policy updates: every update steps the critic,
the first and then every d-th the actor too, in the default order and with parallel_update alike; the phase survives
a checkpoint. LearnerConfig.actor_batch_size: the actor's step on the batch's first k rows only."""

from __future__ import annotations

import math
import threading

import pytest
import torch

from common.config import ConfigError, LearnerConfig
from learner.ddpg import DDPG


def _agent(delay: int, parallel: bool = False) -> DDPG:
    torch.manual_seed(0)
    return DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, policy_delay=delay, parallel_update=parallel),
                torch.device("cpu"))


def _batch(seed: int, n: int = 64):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 7, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            -torch.randint(0, 2, (n,), generator=g).float(), torch.randn(n, 7, generator=g))


def _snapshot(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def _changed(before: list[torch.Tensor], net: torch.nn.Module) -> bool:
    return any(not torch.equal(x, y) for x, y in zip(before, net.parameters(), strict=True))


def _which_steps(agent: DDPG, updates: int) -> list[tuple[bool, bool]]:
    """(actor changed, critic changed) for each of `updates` updates on fresh batches."""
    seen = []
    for i in range(updates):
        actor, critic = _snapshot(agent.actor), _snapshot(agent.critic)
        agent.update(*_batch(i))
        seen.append((_changed(actor, agent.actor), _changed(critic, agent.critic)))
    return seen


@pytest.mark.parametrize("parallel", [False, True], ids=["default-order", "parallel-update"])
def test_the_actor_steps_at_the_first_and_every_third_update_the_critic_at_every_one(parallel):
    agent = _agent(3, parallel)
    try:
        assert _which_steps(agent, 7) == [(True, True), (False, True), (False, True)] * 2 + [(True, True)]
        assert agent.updates == 7
    finally:
        agent.close()


@pytest.mark.parametrize("parallel", [False, True], ids=["default-order", "parallel-update"])
def test_policy_delay_1_is_the_update_as_before_bit_for_bit(parallel):
    """The default (1) takes the same steps as an agent whose config does not mention it."""
    torch.manual_seed(0)
    plain = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, parallel_update=parallel), torch.device("cpu"))
    delayed = _agent(1, parallel)
    try:
        for i in range(4):
            plain.update(*_batch(i))
            delayed.update(*_batch(i))
        for a, b in zip(_snapshot(plain.actor) + _snapshot(plain.critic),
                        _snapshot(delayed.actor) + _snapshot(delayed.critic), strict=True):
            assert torch.equal(a, b)
    finally:
        plain.close()
        delayed.close()


def test_updates_without_an_actor_step_report_the_last_actor_loss():
    agent = _agent(2)
    first = agent.update(*_batch(0))
    second = agent.update(*_batch(1))
    third = agent.update(*_batch(2))
    assert math.isfinite(first.actor_loss) and second.actor_loss == first.actor_loss
    assert third.actor_loss != first.actor_loss  # a new actor step on a new batch


def test_the_phase_survives_a_checkpoint_and_an_old_checkpoint_starts_at_phase_0():
    agent = _agent(2)
    agent.update(*_batch(0))  # update 1: both; the next steps the critic alone
    state = agent.state_dict()
    resumed = _agent(2)
    resumed.load_state_dict(state)
    assert resumed.updates == 1
    assert _which_steps(resumed, 2) == [(False, True), (True, True)]
    old = {k: v for k, v in state.items() if k != "updates"}  # written before policy_delay existed
    older = _agent(2)
    older.load_state_dict(old)
    assert older.updates == 0 and _which_steps(older, 1) == [(True, True)]


@pytest.mark.parametrize("bad", [0, -1, 101])
def test_policy_delay_out_of_range_names_the_field(bad):
    with pytest.raises(ConfigError, match=r"policy_delay: must be in \[1, 100\]"):
        LearnerConfig(policy_delay=bad).validate()


def test_parallel_critic_only_updates_take_the_target_from_the_worker_and_match_a_hand_written_reference():
    """parallel_update with policy_delay 2: update 1 is the reference order (both gradients from the critic before
    it), update 2 the critic's step alone; its TD target, computed in the worker thread, is the same to the bit."""
    from learner.ddpg import actor_loss, critic_loss

    par, ref = _agent(2, parallel=True), _agent(2)
    seen = []
    target = par.target
    par.target = lambda *a: (seen.append(threading.current_thread().name), target(*a))[1]
    try:
        for i in range(2):
            par.update(*_batch(i))
        og, a, r, nog = _batch(0)  # by hand: the reference order ...
        y = ref.target(r, nog)
        ref.critic_opt.zero_grad(set_to_none=True)
        critic_loss(ref.critic(og, a), y).backward()
        pi = ref.actor(og)
        params = list(ref.actor.parameters())
        grads = torch.autograd.grad(actor_loss(ref.critic(og, pi), pi, ref.cfg.action_l2, ref.max_action), params)
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        ref.actor_opt.step()
        ref.critic_opt.step()
        og, a, r, nog = _batch(1)  # ... then the critic alone
        ref.critic_opt.zero_grad(set_to_none=True)
        critic_loss(ref.critic(og, a), ref.target(r, nog)).backward()
        ref.critic_opt.step()
        for x, y in zip(_snapshot(par.actor) + _snapshot(par.critic), _snapshot(ref.actor) + _snapshot(ref.critic),
                        strict=True):
            assert torch.equal(x, y)
        assert seen[0] == threading.current_thread().name and seen[1].startswith("ddpg-actor-step")
    finally:
        par.close()


def _step_by_hand(agent: DDPG, og, a, r, nog, k: int, reference_order: bool) -> None:
    """One update written out: the critic's step on the whole batch, the actor's on its first k rows, against the
    critic before the update (the reference order) or after it (the default)."""
    from learner.ddpg import actor_loss, critic_loss

    def actor_grads():
        pi = agent.actor(og[:k])
        params = list(agent.actor.parameters())
        la = actor_loss(agent.critic(og[:k], pi), pi, agent.cfg.action_l2, agent.max_action)
        for p, g in zip(params, torch.autograd.grad(la, params), strict=True):
            p.grad = g

    if reference_order:
        actor_grads()
    agent.critic_opt.zero_grad(set_to_none=True)
    critic_loss(agent.critic(og, a), agent.target(r, nog)).backward()
    agent.critic_opt.step()
    if not reference_order:
        actor_grads()
    agent.actor_opt.step()


@pytest.mark.parametrize("parallel", [False, True], ids=["default-order", "parallel-update"])
def test_a_smaller_actor_batch_steps_the_actor_on_the_batch_s_first_rows_only(parallel):
    """actor_batch_size k: the actor's step is the one on the batch's first k rows; the critic's uses all."""
    torch.manual_seed(0)
    small = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, actor_batch_size=16, parallel_update=parallel),
                 torch.device("cpu"))
    by_hand = _agent(1)
    try:
        for i in range(2):
            small.update(*_batch(i))
            _step_by_hand(by_hand, *_batch(i), k=16, reference_order=parallel)
        for x, y in zip(_snapshot(small.actor) + _snapshot(small.critic),
                        _snapshot(by_hand.actor) + _snapshot(by_hand.critic), strict=True):
            assert torch.equal(x, y)
    finally:
        small.close()


def test_actor_batch_size_out_of_range_or_with_the_synergy_gradient_names_the_field():
    LearnerConfig(batch_size=512, actor_batch_size=256).validate()
    for bad in (-1, 513):
        with pytest.raises(ConfigError, match=r"actor_batch_size: must be in \[0, batch_size = 512\]"):
            LearnerConfig(batch_size=512, actor_batch_size=bad).validate()
    with pytest.raises(ConfigError, match="actor_batch_size: not with synergy_gradient"):
        LearnerConfig(actor_batch_size=128, synergy="est.pt", synergy_gradient=True).validate()
