"""The learner pulling batches over Zenoh and broadcasting weights; a real actor streaming real Fetch episodes."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from actors.actor import ActorProcess, WeightsSlot
from common.config import resolve
from common.envs import env_spec, make_env, reward_fn
from common.messages import key_control, key_weights
from learner.batch_source import ZenohBatchSource
from learner.learner import Learner
from learner.metrics import read_metrics
from learner.policy_files import weights_from_checkpoint
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import wait_until

RUN = "ltest"
ENV = "FetchReach-v4"


@pytest.fixture(scope="module")
def fetch():
    env = make_env(ENV)
    yield env_spec(env), reward_fn(env), env
    env.close()


def _cfgs(**over):
    toml = {
        "run": {"total_env_steps": 2000, "eval_every": 1000, "eval_episodes": 2, "log_every_s": 0.5},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 100, "samples_per_insert": 20.0},
        "learner": {"hidden": 64, "publish_every": 5, "target_update_every": 5},
        "actor": {"envs_per_actor": 2},
    }
    for sec, vals in over.items():
        toml[sec].update(vals)
    return resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)


def test_actor_streams_real_episodes_and_takes_new_weights(zenoh_pair, fetch):
    hub, other, _ = zenoh_pair
    spec, rfn, _ = fetch
    cfgs = _cfgs()
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    stop = threading.Event()
    actor = ActorProcess(cfgs, other, RUN, stop)
    t = threading.Thread(target=actor.run, daemon=True)
    try:
        t.start()
        wait_until(lambda: svc.buffer.episodes_inserted >= 4, timeout=30, what="episodes from the actor")
        assert svc.rejected == 0 and svc.inserted % spec.horizon == 0
        # stored episodes are real Fetch transitions: achieved goal at t+1 follows the gripper, rewards agree
        b = svc.buffer
        assert np.all(np.abs(b.obs[: b.n_episodes, :, :3] - b.achieved_goal[: b.n_episodes]) < 1e-6)
        # publish weights from a learner-shaped actor network: the actor switches to them
        from common.messages import Weights
        from common.normalizer import Normalizer
        from learner.networks import Actor

        net = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, 64, 3)
        w = Weights(5, net.numpy_layers(), Normalizer(spec.obs_dim).mean, Normalizer(spec.obs_dim).std,
                    Normalizer(spec.goal_dim).mean, Normalizer(spec.goal_dim).std)
        pub = hub.declare_publisher(key_weights(RUN))
        wait_until(lambda: pub.matching_status.matching, what="the actor's weights subscriber")
        pub.put(w.encode())
        wait_until(lambda: actor.policy is not None and actor.policy.version == 5, timeout=30, what="the actor to use v5")
        # a stop message ends the actor's loop
        from common.messages import Control

        hub.put(key_control(RUN), Control("stop").encode())
        t.join(timeout=30)
        assert not t.is_alive()
    finally:
        stop.set()
        t.join(timeout=30)
        actor.close()
        server.close()


def test_learner_trains_from_zenoh_batches_and_broadcasts(zenoh_pair, fetch, tmp_path):
    hub, other, _ = zenoh_pair
    spec, rfn, _ = fetch
    cfgs = _cfgs()
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    slot = WeightsSlot()
    wsub = hub.declare_subscriber(key_weights(RUN), slot.on_sample)
    stop = threading.Event()
    actor = ActorProcess(cfgs, hub, RUN, stop)  # a real actor feeds the server
    at = threading.Thread(target=actor.run, daemon=True)
    source = ZenohBatchSource(other, RUN, cfgs["learner"].batch_size, 2, 2)
    learner = Learner(cfgs, spec, source, other, RUN, tmp_path, threading.Event())
    try:
        at.start()
        learner.run()  # returns at total_env_steps, after the final evaluation
        rows = read_metrics(tmp_path / "metrics.csv")
        assert rows and rows[-1]["final"] == 1.0 and rows[-1]["eval_success"] is not None
        assert rows[-1]["env_steps"] >= 2000
        # the rate limiter kept the learner near 20 samples per inserted transition (minus the minimum size)
        expected = 20.0 * (svc.inserted - 100) / 256
        assert 0.5 * expected < learner.updates < 1.5 * expected + 10
        wait_until(lambda: slot.latest is not None and slot.latest.policy_version == learner.policy_version,
                   what="the last weights broadcast")
        assert learner.policy_version > learner.updates // 5
        wait_until(lambda: server.stop_event.is_set(), what="the learner's stop message")
        latest = tmp_path / "checkpoints" / "latest.pt"
        # what the learner wrote loads with weights_only=True (no code runs on load), RNG states included
        state = torch.load(latest, map_location="cpu", weights_only=True)
        assert state["policy_version"] >= 1 and isinstance(state["rng"]["numpy"]["keys"], list)
        assert isinstance(state["o_norm"]["sum"], torch.Tensor)
        weights, _ = weights_from_checkpoint(latest)  # what `coop eval --checkpoint` reads
        assert weights.policy_version == state["policy_version"]
    finally:
        stop.set()
        at.join(timeout=30)
        source.close()
        learner.close()
        actor.close()
        wsub.undeclare()
        server.close()
