"""The normaliser that follows new episodes (`--normalizer-source episodes`), end to end over real Zenoh on loopback:
a replay server draws one HER row per inserted transition, the learner's Zenoh batch source asks for them with its
batches, and a real learner folds each exactly once (its normaliser counts the run's transitions, not its samples)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from common.config import ReplayConfig, resolve
from learner.batch_source import InProcessBatchSource, ZenohBatchSource, _split
from learner.learner import Learner
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import make_episodes, wait_until

RUN = "ntest"


def _cfgs(source: str = "batches", **learner):
    toml = {
        "run": {"total_env_steps": 10_000, "eval_process": False},
        "env": {"env": "FetchReach-v4"},
        "replay": {"min_size_to_sample": 1, "samples_per_insert": 0.0, "max_abs_value": 1e6},
        "learner": {"hidden": 16, "batch_size": 32, "normalizer_source": source, **learner},
    }
    return resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)


def _episodes(spec, n, seed):
    return make_episodes(n, spec.horizon, spec.obs_dim, spec.goal_dim, spec.act_dim, seed=seed)


def test_a_learner_folds_each_new_transition_once_over_zenoh(zenoh_pair, fetch, tmp_path):
    hub, other, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs("episodes")
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    lc = cfgs["learner"]
    source = ZenohBatchSource(other, RUN, lc.batch_size, 2, 2, spec=spec, max_abs_value=1e6,
                              norm_rows=lc.norm_rows_per_reply())
    learner = Learner(cfgs, spec, source, other, RUN, tmp_path / "run", threading.Event())
    try:
        inserted = []
        for seed in range(3):  # three inserts, each trained on before the next: rows come as the episodes do
            eps = _episodes(spec, 2, seed)
            eps.obs += 5.0 * (seed + 1)  # each insert's own level: the mean below is these episodes' and no others'
            inserted.append(eps)
            svc.insert(eps)
            want = sum(e.n for e in inserted) * spec.horizon

            def trained_on_all(want=want) -> bool:
                got = source.next_batch(timeout=1.0)
                if got is not None:
                    learner.train_step(got[0])
                return learner.o_norm.count >= want

            wait_until(trained_on_all, 20.0, what=f"the normaliser to take in {want} transitions")
            assert learner.o_norm.count == want  # each transition once, however many batches were trained on
        assert learner.updates * lc.batch_size > learner.o_norm.count  # (batches alone would have counted these)
        # the rows are these episodes' own observations: the normaliser's mean is theirs (obs at t < T)
        obs = np.concatenate([e.obs[:, :-1] for e in inserted]).reshape(-1, spec.obs_dim)
        np.testing.assert_allclose(learner.o_norm.mean, obs.mean(0), atol=0.35)
        assert svc.stats_values()["norm_rows_sent"] == learner.o_norm.count
        assert source.bad_replies == 0
    finally:
        learner.close()
        source.close()
        server.close()


def test_the_default_normaliser_counts_every_training_sample(zenoh_pair, fetch, tmp_path):
    hub, _, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs("batches")
    svc = ReplayService(spec, cfgs["replay"], rfn)
    svc.insert(_episodes(spec, 2, 0))
    source = InProcessBatchSource(svc, 32)
    learner = Learner(cfgs, spec, source, hub, RUN, tmp_path / "run", threading.Event())
    try:
        for _ in range(5):
            learner.train_step(source.next_batch(1.0)[0])
        assert learner.o_norm.count == 5 * 32
        assert svc.stats_values()["norm_rows_sent"] == 0
    finally:
        learner.close()


@pytest.mark.parametrize("learner, refusal", [({"source": "episodes"}, "normalizer_source"), ({"n_step": 3}, "n_step")])
def test_a_learner_refuses_a_source_that_does_not_ask_for_what_it_needs(zenoh_pair, fetch, tmp_path, learner, refusal):
    """Normaliser rows (normalizer_source 'episodes') and n-step returns are asked by the batch source: a learner
    that needs them refuses a source that would not ask."""
    hub, _, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs(**learner)
    svc = ReplayService(spec, ReplayConfig(min_size_to_sample=1), rfn)
    with pytest.raises(ValueError, match=refusal):
        Learner(cfgs, spec, InProcessBatchSource(svc, 32), hub, RUN, tmp_path / "run", threading.Event())


def test_a_learner_following_episodes_says_so_when_no_reply_carries_rows(zenoh_pair, fetch, tmp_path, capsys):
    """A replay server older than the learner ignores `norm_rows`: its replies carry none, and the learner says so
    instead of training on with an empty normaliser in silence."""
    import learner.learner as learner_mod

    hub, _, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs("episodes")
    svc = ReplayService(spec, cfgs["replay"], rfn)
    svc.insert(_episodes(spec, 2, 0))

    class OldServerSource(InProcessBatchSource):  # asks for rows; gets replies without any, as from an old server
        def next_batch(self, timeout):
            return _split(svc.sample(self.batch_size, 1, timeout=timeout))[0]

    source = OldServerSource(svc, 32, norm_rows=100)
    learner = Learner(cfgs, spec, source, hub, RUN, tmp_path / "run", threading.Event())
    try:
        for _ in range(learner_mod.WARN_AFTER_BATCHES):
            learner.train_step(source.next_batch(1.0)[0])
        assert "no batch reply in 200 updates carried normaliser rows" in capsys.readouterr().out
        assert learner.o_norm.count == 0
    finally:
        learner.close()


@pytest.mark.parametrize("parallel", [False, True])
def test_a_learner_asking_for_n_step_returns_gets_and_trains_on_them_over_zenoh(zenoh_pair, fetch, tmp_path, parallel,
                                                                                  monkeypatch):
    """LearnerConfig.n_step through a real replay server and the learner's Zenoh batch source: each reply's rows
    carry gamma^n' (n' <= 3, fewer only near an episode's end), and the learner's TD target uses them."""
    import learner.ddpg as ddpg_mod

    hub, other, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs(n_step=3, parallel_update=parallel)
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    lc = cfgs["learner"]
    source = ZenohBatchSource(other, RUN, lc.batch_size, 2, 2, spec=spec, max_abs_value=1e6, **lc.request_extras())
    learner = Learner(cfgs, spec, source, other, RUN, tmp_path / "run", threading.Event())
    seen = []
    real = ddpg_mod.td_target
    monkeypatch.setattr(ddpg_mod, "td_target", lambda r, q, g, c: seen.append(g) or real(r, q, g, c))
    try:
        svc.insert(_episodes(spec, 4, 0))
        replies = []

        def a_batch() -> bool:
            got = source.next_batch(timeout=1.0)
            if got is not None:
                replies.append(got)
            return bool(replies)

        wait_until(a_batch, 20.0, what="a batch")
        batch = replies[0][0]
        d = batch["discounts"]
        assert d.shape == (lc.batch_size,) and np.isclose(d[:, None], [lc.gamma ** k for k in (1, 2, 3)]).any(1).all()
        assert (np.isclose(d, lc.gamma**3)).mean() > 0.6  # most rows are not in an episode's last two steps
        learner.train_step(batch)
        assert len(seen) == 1 and torch.equal(seen[0], torch.from_numpy(np.array(d)))  # the target used them
        assert source.bad_replies == 0 and learner.updates == 1
    finally:
        learner.close()
        source.close()
        server.close()
