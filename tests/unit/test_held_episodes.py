"""The actor's hold of episodes while no replay server is alive: bounded, oldest first, the oldest dropped."""

from __future__ import annotations

import numpy as np
import pytest

from actors.held import HeldEpisodes
from common.config import ConfigError, resolve
from tests.conftest import make_episodes


def _ids(held: HeldEpisodes) -> list[float]:
    """The episode ids (make_episodes encodes them in achieved_goal[:, 0, 0]) held, oldest first."""
    out = []
    while held.oldest() is not None:
        out += held.pop_oldest().achieved_goal[:, 0, 0].tolist()
    return out


def test_holds_in_order_and_drops_the_oldest_episodes_when_full():
    held = HeldEpisodes(5)
    assert not held.full and len(held) == 0 and held.oldest() is None
    assert held.add(make_episodes(2, 4, seed=1)) == 0  # ids 1000, 1001
    assert held.add(make_episodes(2, 4, seed=2)) == 0  # 2000, 2001
    assert not held.full
    assert held.add(make_episodes(2, 4, seed=3)) == 1  # one too many: 1000 goes
    assert held.full and len(held) == 5 and held.dropped == 1
    oldest = held.oldest()
    assert oldest.n == 1 and oldest.obs.shape[0] == oldest.actions.shape[0] == oldest.ep_return.shape[0] == 1
    assert held.add(make_episodes(3, 4, seed=4)) == 3  # 1001, 2000, 2001
    assert held.dropped == 4
    assert _ids(held) == [3000.0, 3001.0, 4000.0, 4001.0, 4002.0]
    assert len(held) == 0 and not held.full


def test_a_message_bigger_than_the_hold_keeps_its_newest_episodes():
    held = HeldEpisodes(2)
    eps = make_episodes(3, 4, seed=5)
    assert held.add(eps) == 1
    kept = held.pop_oldest()
    assert kept.achieved_goal[:, 0, 0].tolist() == [5001.0, 5002.0]
    assert np.array_equal(kept.obs, eps.obs[1:]) and np.array_equal(kept.desired_goal, eps.desired_goal[1:])


def test_a_hold_of_zero_drops_everything():
    held = HeldEpisodes(0)
    assert held.full
    assert held.add(make_episodes(2, 4)) == 2 and held.dropped == 2 and held.oldest() is None


def test_max_held_episodes_is_validated():
    with pytest.raises(ValueError, match="max_held_episodes"):
        HeldEpisodes(-1)
    with pytest.raises(ConfigError, match="max_held_episodes"):
        resolve(["actor"], None, {"actor": {"max_held_episodes": -3}})
    assert resolve(["actor"], None, {})["actor"].max_held_episodes == 256
