"""The learner_update benchmark's premise: its synthetic "long run" optimiser state is subnormal and stays so."""

from __future__ import annotations

import threading

import torch

from benchmarks.learner_update import SUBNORMAL_FLOOR, age_like_a_long_run
from common.config import LearnerConfig
from learner.ddpg import DDPG


def test_aged_optimiser_state_is_subnormal_and_stays_subnormal():
    # In a thread of its own with flush-to-zero off (a Learner built earlier in this process may have set it, and new
    # threads inherit the flag): the benchmark's baseline side runs without it.
    errors: list[BaseException] = []

    def body() -> None:
        try:
            torch.set_flush_denormal(False)
            _check_aged_state()
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(e)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    if errors:
        raise errors[0]


def _check_aged_state() -> None:
    torch.manual_seed(0)
    agent = DDPG(25, 3, 4, 1.0, LearnerConfig(hidden=64, layers=3), torch.device("cpu"))
    batch = (torch.randn(128, 28), torch.rand(128, 4) * 2 - 1, -torch.ones(128), torch.randn(128, 28))
    share = age_like_a_long_run(agent, batch, dead_share=0.4)
    assert 0.2 < share < 0.6  # FetchPush checkpoints: 44%
    for _ in range(20):
        agent.update(*batch)
    tiny = torch.finfo(torch.float32).tiny
    st = agent.critic_opt.state[agent.critic.net[2].weight]  # second hidden layer
    m = st["exp_avg"].abs()
    stuck = (m > 0) & (m < tiny)
    assert stuck.float().mean() > 0.3  # the dead units' moments sit at the floor, as in a run
    assert float(m[stuck].max()) <= SUBNORMAL_FLOOR
