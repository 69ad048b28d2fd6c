"""LearnerConfig.parallel_update: the actor's and the critic's steps of one update computed at once in two threads,
both from the critic before the update (the reference's order)."""

from __future__ import annotations

import threading

import pytest
import torch

from common.config import ConfigError, LearnerConfig
from learner.ddpg import DDPG, actor_loss, critic_loss


def _agent(parallel: bool, twin: bool = False) -> DDPG:
    torch.manual_seed(0)
    return DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=32, layers=2, parallel_update=parallel, twin_critics=twin),
                torch.device("cpu"))


def _batch(seed: int = 0, n: int = 64):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 7, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            -torch.randint(0, 2, (n,), generator=g).float(), torch.randn(n, 7, generator=g))


def _reference_order_update(agent: DDPG, og, a, r, nog) -> None:
    """Both gradients from the critic before the update, computed one after the other, then both steps."""
    y = agent.target(r, nog)
    agent.critic_opt.zero_grad(set_to_none=True)
    critic_loss(agent.critic(og, a), y).backward()
    pi = agent.actor(og)
    la = actor_loss(agent.critic(og, pi), pi, agent.cfg.action_l2, agent.max_action)
    params = list(agent.actor.parameters())
    for p, grad in zip(params, torch.autograd.grad(la, params), strict=True):
        p.grad = grad
    agent.actor_opt.step()
    agent.critic_opt.step()


def _params(agent: DDPG) -> list[torch.Tensor]:
    return [p.detach().clone() for net in (agent.actor, agent.critic) for p in net.parameters()]


def test_the_parallel_update_is_the_reference_order_bit_for_bit_and_not_the_default_order():
    par, ref, seq = _agent(True), _agent(False), _agent(False)
    try:
        for step in range(3):
            batch = _batch(step)
            par.update(*batch)
            _reference_order_update(ref, *batch)
            seq.update(*batch)
        for x, y in zip(_params(par), _params(ref), strict=True):
            assert torch.equal(x, y)
        # the default steps the actor against the updated critic: a different actor after the same batches
        assert any(not torch.equal(x, y) for x, y in zip(_params(par), _params(seq), strict=True))
    finally:
        par.close()


def test_the_actor_step_runs_in_the_worker_thread(monkeypatch):
    agent = _agent(True)
    seen = {}
    step = agent._actor_step

    def recording(og):
        seen["thread"] = threading.current_thread().name
        return step(og)

    monkeypatch.setattr(agent, "_actor_step", recording)
    try:
        r = agent.update(*_batch())
        assert seen["thread"].startswith("ddpg-actor-step")
        assert r.actor_loss == r.actor_loss and r.critic_loss > 0.0  # finite numbers came back
        for p in agent.critic.parameters():  # the critic's own loss's gradients: finite
            assert p.grad is not None and torch.isfinite(p.grad).all()
    finally:
        agent.close()


def test_the_parallel_update_learns_a_fixed_batch_with_twin_critics_and_reraises_the_actor_s_error(monkeypatch):
    agent = _agent(True, twin=True)
    try:
        og, a, _, nog = _batch()
        r = -torch.ones(len(og))
        first = agent.update(og, a, r, nog).critic_loss
        for _ in range(200):
            last = agent.update(og, a, r, nog).critic_loss
        assert last < 0.1 * first
        critic_before = [p.detach().clone() for p in agent.critic.parameters()]

        def failing(og):
            raise FloatingPointError("the actor's step failed")

        monkeypatch.setattr(agent, "_actor_step", failing)
        with pytest.raises(FloatingPointError, match="actor's step"):  # raised in the worker, re-raised here ...
            agent.update(og, a, r, nog)
        for x, y in zip(critic_before, agent.critic.parameters(), strict=True):  # ... before the critic stepped
            assert torch.equal(x, y)
        monkeypatch.undo()
        agent.update(og, a, r, nog)  # and the agent still works after it
    finally:
        agent.close()


def test_parallel_update_refuses_the_synergy_gradient():
    LearnerConfig(parallel_update=True).validate()
    with pytest.raises(ConfigError, match="parallel_update"):
        LearnerConfig(parallel_update=True, synergy="est.pt", synergy_gradient=True).validate()
