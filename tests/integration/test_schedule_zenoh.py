"""A `--schedule` followed by a real learner and a real actor over Zenoh on loopback.

The learner (`learner.learner.Learner`) changes its learning rates when the run's env steps pass a phase; the actor
(`actors.actor.ActorProcess`, real FetchPickAndPlace environments) reads the run's env steps from the weights it
receives and changes its exploration and its share of grasped starts from its next episode on; weights that do not
say their env steps leave its phase alone.
"""

from __future__ import annotations

import threading

import pytest

from actors.actor import ActorProcess
from common.config import resolve
from common.envs import env_spec, make_env, reward_fn
from common.messages import key_weights
from learner.adam import learning_rate
from learner.batch_source import InProcessBatchSource
from learner.learner import Learner
from replay_server.service import ReplayService
from tests.conftest import wait_until

RUN = "schedtest"
ENV = "FetchPickAndPlace-v4"
SCHEDULE = "1000: noise_eps=0.05, random_eps=0, lr_actor=2e-4; 2000: grasp_start_prob=0.5, lr_critic=3e-4"


@pytest.fixture(scope="module")
def pick():
    env = make_env(ENV)
    yield env_spec(env), reward_fn(env)
    env.close()


def _cfgs():
    toml = {
        "run": {"total_env_steps": 10_000, "eval_process": False, "schedule": SCHEDULE},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 100, "samples_per_insert": 0.0},
        "learner": {"hidden": 32, "lr_actor": 1e-3, "lr_critic": 1e-3},
        "actor": {"envs_per_actor": 2, "noise_eps": 0.2, "random_eps": 0.3},
    }
    return resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)


def _lrs(learner) -> tuple[float, float]:
    return (learning_rate(learner.agent.actor_opt), learning_rate(learner.agent.critic_opt))


def test_learner_and_actor_follow_the_schedule_by_the_runs_env_steps(zenoh_pair, pick, tmp_path, capsys):
    hub, other, _ = zenoh_pair
    spec, rfn = pick
    cfgs = _cfgs()
    svc = ReplayService(spec, cfgs["replay"], rfn)
    learner = Learner(cfgs, spec, InProcessBatchSource(svc, 8), hub, RUN, tmp_path / "run", threading.Event())
    actor = ActorProcess(cfgs, other, RUN, threading.Event())
    try:
        def at(env_steps: int) -> None:
            """The run at `env_steps`: the learner applies its phase and publishes; the actor holds those weights."""
            learner.steps.offset = env_steps - learner.steps.seen
            learner.apply_schedule()

            published: set = set()

            def arrived() -> bool:
                """True once the actor holds any of the weights published here (all say `env_steps`); else publish
                once more (until the actor's subscriber is matched). Comparing with only the newest would race its
                delivery, as each poll publishes a newer one."""
                latest = actor.weights.latest
                if latest is not None and latest.order in published:
                    return True
                published.add(learner.publish_weights().order)
                return False

            wait_until(arrived, timeout=30, interval=0.1, what=f"weights at {env_steps} env steps at the actor")

        at(500)
        assert actor.apply_schedule() == "" and actor.exploration == (0.2, 0.3) and _lrs(learner) == (1e-3, 1e-3)
        assert [env.prob for env in actor.envs] == [0.0, 0.0]  # built able to start grasped: the schedule raises it

        at(1000)
        assert _lrs(learner) == (2e-4, 1e-3)
        eps = actor.collect(seed=1)  # the actor applies the phase before its next episode
        assert eps.obs.shape[0] == 2
        assert actor.exploration == (0.05, 0.0) and [env.prob for env in actor.envs] == [0.0, 0.0]

        at(2500)
        assert _lrs(learner) == (2e-4, 3e-4)
        assert actor.apply_schedule() == "grasp_start_prob 0 -> 0.5"
        assert actor.exploration == (0.05, 0.0) and [env.prob for env in actor.envs] == [0.5, 0.5]

        stale = learner.current_weights()
        stale.env_steps, stale.policy_version = 0, learner.policy_version + 1  # a sender that does not say
        wait_until(lambda: hub.put(key_weights(RUN), stale.encode()) or actor.weights.latest.order == stale.order,
                   timeout=30, interval=0.1, what="weights without env steps at the actor")
        assert actor.weights.latest.env_steps == 0
        assert actor.apply_schedule() == "" and actor.schedule.phase == 2

        out = capsys.readouterr().out
        assert "[learner] schedule: phase 1 (from 1000 env steps) at 1000 env steps: lr_actor 0.001 -> 0.0002" in out
        assert "[learner] schedule: phase 2 (from 2000 env steps) at 2500 env steps: lr_critic 0.001 -> 0.0003" in out
        assert "schedule: phase 1 (from 1000 env steps) at the run's 1000 env steps: noise_eps 0.2 -> 0.05, random_eps 0.3 -> 0" in out
    finally:
        actor.close()
        learner.close()
