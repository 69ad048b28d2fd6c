from __future__ import annotations

import threading

import numpy as np
import pytest

from common.config import ReplayConfig
from replay_server.rate_limiter import RateLimiter
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward


def test_min_size():
    rl = RateLimiter(min_size_to_sample=100)
    assert not rl.can_sample(99, 0)
    assert rl.can_sample(100, 0)
    assert rl.can_insert(10**9, 0)  # no ratio: inserts always allowed


def test_ratio_with_tolerance():
    rl = RateLimiter(min_size_to_sample=100, samples_per_insert=10.0, tolerance=20.0)
    # 100 beyond the minimum inserted -> target 1000 samples; tolerance 20 transitions = 200 samples
    assert rl.can_sample(200, 1000 + 199)
    assert not rl.can_sample(200, 1000 + 200)  # learner at the upper bound: sampling waits
    assert rl.can_insert(200, 1000)
    assert not rl.can_insert(200, 0)  # learner 1000 samples behind: actors wait


def test_never_deadlocks_even_with_zero_tolerance():
    rl = RateLimiter(min_size_to_sample=10, samples_per_insert=3.0, tolerance=0.0)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        inserts, samples = int(rng.integers(10, 10_000)), int(rng.integers(0, 30_000))
        assert rl.can_sample(inserts, samples) or rl.can_insert(inserts, samples)


@pytest.mark.parametrize("field", ["min_size_to_sample", "samples_per_insert", "tolerance"])
def test_bad_values_name_the_field(field):
    kwargs = {"min_size_to_sample": 10, "samples_per_insert": 1.0, "tolerance": 1.0, field: -1}
    with pytest.raises(ValueError, match=field):
        RateLimiter(**kwargs)


def test_service_holds_sampling_to_the_ratio(tiny_spec):
    cfg = ReplayConfig(min_size_to_sample=10, samples_per_insert=4.0, samples_per_insert_tolerance=0.0)
    svc = ReplayService(tiny_spec, cfg, sparse_reward())
    assert svc.sample(8, timeout=0.01) is None  # empty
    svc.insert(make_episodes(2, tiny_spec.horizon))  # 20 transitions: 10 beyond the minimum -> 40 samples
    got = 0
    while svc.sample(8, timeout=0.01) is not None:
        got += 8
    assert got == 40
    assert svc.insert_allowed()
    # a waiting sampler is released by the next insert
    out = []
    t = threading.Thread(target=lambda: out.append(svc.sample(8, timeout=5.0)))
    t.start()
    svc.insert(make_episodes(1, tiny_spec.horizon, seed=1))
    t.join(timeout=5.0)
    assert out and out[0] is not None


def test_service_rejects_bad_messages_and_keeps_buffer(tiny_spec):
    svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=1, samples_per_insert=0), sparse_reward())
    assert svc.insert_payload(make_episodes(2, tiny_spec.horizon).encode())
    before = svc.buffer.obs.copy()
    assert not svc.insert_payload(b"junk")
    assert not svc.insert_payload(make_episodes(2, tiny_spec.horizon + 1).encode())  # wrong horizon
    assert not svc.insert_payload(make_episodes(2, tiny_spec.horizon, obs_dim=5).encode())  # wrong obs dim
    assert svc.rejected == 3 and "shape" in svc.last_reject_reason
    assert svc.inserted == 2 * tiny_spec.horizon and svc.buffer.n_episodes == 2
    np.testing.assert_array_equal(svc.buffer.obs, before)
    assert svc.status().rejected == 3
