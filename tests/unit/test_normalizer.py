from __future__ import annotations

import numpy as np

from common.normalizer import Normalizer, normalize


def test_running_stats_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(5000, 4))
    n = Normalizer(4)
    for chunk in np.array_split(x, 7):
        n.update(chunk)
    assert n.count == 5000
    np.testing.assert_allclose(n.mean, x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(n.std, x.std(0), rtol=1e-4)


def test_empty_is_identity_and_std_floor():
    n = Normalizer(2, eps=0.01)
    np.testing.assert_array_equal(n.normalize(np.array([[0.5, -0.5]])), [[0.5, -0.5]])
    n.update(np.ones((10, 2)))  # zero variance
    np.testing.assert_allclose(n.std, [0.01, 0.01])


def test_clip_range():
    out = normalize(np.array([[100.0, -100.0, 0.0]]), np.zeros(3, np.float32), np.ones(3, np.float32), 5.0)
    np.testing.assert_array_equal(out, [[5.0, -5.0, 0.0]])
    assert out.dtype == np.float32


def test_state_round_trip():
    a = Normalizer(3)
    a.update(np.random.default_rng(1).normal(size=(50, 3)))
    b = Normalizer(3)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.std, b.std)
