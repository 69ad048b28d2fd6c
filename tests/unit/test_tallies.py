"""The learner's row tallies (learner/tallies.py) and its env-step count across replay-server restarts
(learner/env_steps.py): pure, no wire."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from common.schedule import parse_schedule
from learner.env_steps import RunEnvSteps
from learner.tallies import SYNERGY_COLUMNS, LossTally, SynergyTally, schedule_columns


def test_losses_are_averaged_over_the_row_and_start_over():
    t = LossTally()
    t.add(1.0, -2.0, -3.0)
    t.add(3.0, float("nan"), -5.0)
    assert t.take() == {"critic_loss": 2.0, "actor_loss": -2.0, "q_mean": -4.0}
    assert t.recent[0] == 3.0 and math.isnan(t.recent[1])
    assert t.take() == {"critic_loss": None, "actor_loss": None, "q_mean": None}  # no update since: no figures


def test_synergy_columns_pool_every_transition_of_the_row():
    t = SynergyTally()
    t.add(r_sum=2.0, r_sq_sum=2.0, n=2, bonus_mean=0.1, joint_loss=0.5)  # r_int 1, 1
    t.add(r_sum=6.0, r_sq_sum=18.0, n=2, bonus_mean=0.3, joint_loss=0.7)  # r_int 3, 3
    assert len(t.rows) == 2
    out = t.take(scale=2.5, weight=0.1)
    assert out["synergy_reward_mean"] == pytest.approx(2.0)  # (1+1+3+3)/4
    assert out["synergy_reward_std"] == pytest.approx(1.0)
    assert out["synergy_bonus_mean"] == pytest.approx(0.2)
    assert out["f_joint_loss"] == pytest.approx(0.6)
    assert (out["synergy_scale"], out["synergy_weight"]) == (2.5, 0.1)
    assert t.rows == []


def test_synergy_columns_are_empty_when_synergy_is_off():
    t = SynergyTally()
    t.add(1.0, 1.0, 1, 0.1, 0.1)
    assert t.take(scale=None, weight=None) == dict.fromkeys(SYNERGY_COLUMNS)


def test_schedule_columns_apply_the_phase_to_the_actor_settings():
    actor = SimpleNamespace(noise_eps=0.2, random_eps=0.3, grasp_start_prob=0.5)
    phases = parse_schedule("100: noise_eps=0.1; 200: grasp_start_prob=0.2")
    before = schedule_columns((1e-3, 2e-3), phases, 50, actor)
    after = schedule_columns((5e-4, 5e-4), phases, 250, actor)
    assert before == {"lr_actor": 1e-3, "lr_critic": 2e-3, "noise_eps": 0.2, "random_eps": 0.3, "grasp_start_prob": 0.5}
    assert after == {"lr_actor": 5e-4, "lr_critic": 5e-4, "noise_eps": 0.1, "random_eps": 0.3, "grasp_start_prob": 0.2}
    assert schedule_columns((1.0, 1.0), (), 0, None)["noise_eps"] is None


def test_the_run_count_never_goes_back_when_a_replay_server_restarts():
    s = RunEnvSteps()
    assert s.take(1000) == 1000
    assert s.take(900) == 1000  # an older status overtaken by a newer one: nothing changes
    assert s.take(400, new_server=True) == 1000  # a new server counting from its snapshot at 400
    assert s.take(500) == 1100
    restored = RunEnvSteps()
    restored.restore(s.state(), env_steps=1100)
    assert restored.value == 1100
    assert restored.take(0) == 1100  # the first status after a resume may come from a server counting from 0
    assert restored.take(10) == 1110
