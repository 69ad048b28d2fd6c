from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import zenoh

from actors.actor import WeightsSlot
from common.messages import Weights


def _sample(w: Weights | bytes):
    payload = w if isinstance(w, bytes) else w.encode()
    return SimpleNamespace(payload=zenoh.ZBytes(payload))  # a real payload, not in shared memory


def _weights(version: int, in_dim: int = 5, out_dim: int = 2) -> Weights:
    layers = [(np.zeros((4, in_dim), np.float32), np.zeros(4, np.float32)), (np.zeros((out_dim, 4), np.float32), np.zeros(out_dim, np.float32))]
    return Weights(version, layers, np.zeros(3, np.float32), np.ones(3, np.float32), np.zeros(in_dim - 3, np.float32), np.ones(in_dim - 3, np.float32))


def test_keeps_the_newest_and_rejects_bad_or_foreign_weights():
    slot = WeightsSlot(in_dim=5, out_dim=2)
    slot.on_sample(_sample(_weights(3)))
    slot.on_sample(_sample(_weights(2)))  # older, arrives late: ignored
    assert slot.latest.policy_version == 3
    slot.on_sample(_sample(b"garbage"))
    slot.on_sample(_sample(_weights(9, in_dim=6)))  # another env's policy
    slot.on_sample(_sample(_weights(9, out_dim=3)))
    assert slot.latest.policy_version == 3 and slot.rejected == 3
    slot.on_sample(_sample(_weights(4)))
    assert slot.latest.policy_version == 4


def test_with_the_run_spec_rejects_other_max_action_and_absurd_version_jumps():
    from common.envs import EnvSpec
    from common.validation import MAX_VERSION_JUMP

    slot = WeightsSlot(spec=EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, horizon=5, max_action=1.0))
    slot.on_sample(_sample(_weights(3)))
    w = _weights(4)
    w.max_action = 2.0
    slot.on_sample(_sample(w))
    slot.on_sample(_sample(_weights(3 + MAX_VERSION_JUMP + 1)))  # would freeze the actor on it: later ones ignored
    slot.on_sample(_sample(_weights(2**62)))
    assert slot.latest.policy_version == 3
    assert slot.rejections.counts() == {"weights.max_action.mismatch": 1, "weights.policy_version.ahead": 1,
                                        "weights.policy_version.range": 1}
    slot.on_sample(_sample(_weights(4)))
    assert slot.latest.policy_version == 4


def _from(incarnation: int, version: int) -> Weights:
    w = _weights(version)
    w.incarnation = incarnation
    return w


def test_follows_a_restarted_learner_and_never_goes_back_to_the_old_one():
    from common.envs import EnvSpec
    from common.messages import new_incarnation

    now = 1.8e9
    old, new = new_incarnation(now_s=now - 600), new_incarnation(now_s=now - 10)
    logged: list[str] = []
    slot = WeightsSlot(spec=EnvSpec(3, 2, 2, 5, 1.0), clock=lambda: now, log=logged.append)
    slot.on_sample(_sample(_from(old, 5000)))
    assert slot.latest.order == (old, 5000) and slot.holding.is_set() and logged == []
    slot.on_sample(_sample(_from(new, 1)))  # restarted without resume: version 1 of a newer incarnation
    assert slot.latest.order == (new, 1) and len(logged) == 1 and f"incarnation {new}" in logged[0]
    slot.on_sample(_sample(_from(old, 5001)))  # the old learner's last broadcast, late: not adopted
    slot.on_sample(_sample(_from(new, 1)))  # a repeat (a query reply beside the broadcast)
    assert slot.latest.order == (new, 1) and slot.stale == 2 and slot.rejected == 0
    slot.on_sample(_sample(_from(new, 2)))
    assert slot.latest.order == (new, 2)
    # within the new incarnation the lead check holds again, measured from its own versions
    slot.on_sample(_sample(_from(new, 2 + 10_001)))
    assert slot.latest.order == (new, 2) and slot.rejections.counts() == {"weights.policy_version.ahead": 1}
    future = new_incarnation(now_s=now + 3600)  # a clock an hour ahead (or a forged id): not believed
    slot.on_sample(_sample(_from(future, 1)))
    assert slot.latest.order == (new, 2) and slot.rejections.count("weights.incarnation.ahead") == 1
