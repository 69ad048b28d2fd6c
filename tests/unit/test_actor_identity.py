"""Actor ids without a central authority: derived from the Zenoh session id, skipping the ids of live actors and
claimed through liveliness (the race itself: tests/integration/test_actor_id_race.py); seeds."""

from __future__ import annotations

import numpy as np
import pytest

from actors.actor import actor_seed_words, first_reset_seed
from actors.identity import AUTO_ACTOR_ID_MIN, derived_actor_id, rival_claimants, session_salt
from common.messages import MAX_ACTOR_ID, key_alive, key_claim, key_claims, key_stats
from common.validation import actor_ident


def test_derived_ids_are_stable_per_session_and_spread_over_the_range():
    zids = [f"{i:032x}" for i in range(1, 301)]
    ids = [derived_actor_id(z, ()) for z in zids]
    assert ids == [derived_actor_id(z, ()) for z in zids]  # a function of the session id
    assert all(AUTO_ACTOR_ID_MIN <= i <= MAX_ACTOR_ID for i in ids)
    assert len(set(ids)) >= 290  # 300 sessions over 64,512 ids: a handful of clashes at most, before liveliness
    for i in ids[:5]:  # valid keys that the learner counts as actors
        assert actor_ident(key_alive("r1", "actor", i)) == i and key_stats("r1", "actor", i) == f"coop/r1/stats/actor/{i}"


def test_ids_held_by_live_actors_are_skipped():
    zid = "a1b2c3"
    first = derived_actor_id(zid, ())
    second = derived_actor_id(zid, {first})
    assert second != first and derived_actor_id(zid, {first, second}) not in {first, second}
    # a tiny range with every hashed candidate taken: the next free id
    assert derived_actor_id(zid, {10, 11, 13}, lo=10, hi=13) == 12
    with pytest.raises(RuntimeError, match="actor_id"):
        derived_actor_id(zid, {10, 11}, lo=10, hi=11)


def test_claim_keys_name_the_id_and_the_claimant():
    assert key_claim("r1", 1500, "ab12-0f") == "coop/r1/claim/actor/1500/ab12-0f"
    assert key_claims("r1", 1500) == "coop/r1/claim/actor/1500/*"
    # a query returns our own token (from the session and through the hub): only other names are rivals
    assert rival_claimants(["ab12-0f", "ab12-0f"], "ab12-0f") == set()
    assert rival_claimants(["ab12-0f", "cd34-01"], "ab12-0f") == {"cd34-01"}


def test_seeds_of_derived_ids_also_depend_on_the_session():
    salt_a, salt_b = session_salt("aa"), session_salt("bb")
    assert salt_a != salt_b and 0 <= salt_a < 2**64
    # explicit ids keep their seeds (reproducible runs, `coop train`): the literals, worked out by hand, are the first reset
    # seeds (seed 3: 3,000,009; each explicit actor 1000 further on), not the formula again
    assert actor_seed_words(3, 1) == [3, 1] and first_reset_seed(3, 1) == 3_001_009
    assert first_reset_seed(0, 0) == 0 and first_reset_seed(3, 0) == 3_000_009 and first_reset_seed(2, 7) == 2_007_006
    # the same derived id taken again later by another session: other exploration noise, other resets
    a = np.random.default_rng(actor_seed_words(3, 5000, 0, salt_a)).standard_normal(4)
    b = np.random.default_rng(actor_seed_words(3, 5000, 0, salt_b)).standard_normal(4)
    assert not np.allclose(a, b)
    assert first_reset_seed(3, 5000, 0, salt_a) != first_reset_seed(3, 5000, 0, salt_b)
    assert 0 <= first_reset_seed(3, 5000, 0, salt_a) < 2**31 - 1
