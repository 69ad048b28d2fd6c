"""128 actors that take a derived id at the same moment, on 128 real Zenoh sessions (clients of one router).

The ids come from a span shrunk to 256 so that the race is sure to bite: taken the old way (skip the live actors'
ids, nothing more), 128 simultaneous actors share ids almost surely (about 31 colliding pairs expected when none sees
another); claimed (`actors.identity.claim_actor_id`), every id is distinct. Both figures are printed (pytest -s).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import Counter
from collections.abc import Callable

import zenoh

from actors.identity import AUTO_ACTOR_ID_MIN, claim_actor_id, derived_actor_id, live_actor_ids
from common.config import ZenohConfig
from common.messages import key_alive
from common.transport import free_tcp_port, open_session

N_ACTORS = 128
LO, HI = AUTO_ACTOR_ID_MIN, AUTO_ACTOR_ID_MIN + 255  # 256 ids


def _unclaimed(session: zenoh.Session, run_id: str) -> tuple[int, int, list]:
    """The derivation without a claim: the first hashed candidate that no live actor holds."""
    return derived_actor_id(str(session.zid()), live_actor_ids(session, run_id), LO, HI), 0, []


def _claimed(session: zenoh.Session, run_id: str) -> tuple[int, int, list]:
    claim = claim_actor_id(session, run_id, LO, HI)
    return claim.actor_id, claim.yielded, [claim.token]


def _race(sessions: list[zenoh.Session], run_id: str, take: Callable) -> tuple[list[int], int, float]:
    """Every session takes an id at once (threads released by one barrier) and declares its alive token, as an actor
    does; (the ids, the candidates given up to rivals, seconds from the release to the last id)."""
    barrier = threading.Barrier(len(sessions) + 1)
    ids: list[int | None] = [None] * len(sessions)
    yielded = [0] * len(sessions)
    tokens: list = []
    errors: list[BaseException] = []
    done_at: list[float] = []
    lock = threading.Lock()

    def actor(i: int, session: zenoh.Session) -> None:
        try:
            barrier.wait(timeout=60)
            ids[i], yielded[i], held = take(session, run_id)
            held.append(session.liveliness().declare_token(key_alive(run_id, "actor", ids[i])))
            with lock:
                tokens.extend(held)
                done_at.append(time.monotonic())
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(e)

    threads = [threading.Thread(target=actor, args=(i, s), daemon=True) for i, s in enumerate(sessions)]
    for t in threads:
        t.start()
    barrier.wait(timeout=60)
    t0 = time.monotonic()
    for t in threads:
        t.join(timeout=120)
    try:
        assert not errors, errors[0]
        assert not any(t.is_alive() for t in threads), "an actor did not take its id within 120 s"
        return [i for i in ids if i is not None], sum(yielded), max(done_at) - t0
    finally:
        for token in tokens:
            token.undeclare()


def test_actors_starting_at_once_take_distinct_ids():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with contextlib.ExitStack() as stack:
        stack.enter_context(open_session(ZenohConfig(mode="router", listen=[ep], shared_memory=False)))
        t0 = time.monotonic()
        sessions = [stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep], shared_memory=False)))
                    for _ in range(N_ACTORS)]
        opened_s = time.monotonic() - t0
        old, _, old_s = _race(sessions, "race-unclaimed", _unclaimed)
        new, yielded, new_s = _race(sessions, "race-claimed", _claimed)
    old_shared = N_ACTORS - len(set(old))  # actors whose id another actor already has
    old_pairs = sum(n * (n - 1) // 2 for n in Counter(old).values())
    new_shared = N_ACTORS - len(set(new))
    print(f"\n{N_ACTORS} sessions opened in {opened_s:.1f} s; ids in [{LO}, {HI}] ({HI - LO + 1} ids)\n"
          f"  without the claim: {old_shared} actors on an id already taken ({old_pairs} colliding pairs), "
          f"{old_s:.2f} s\n"
          f"  with the claim:    {new_shared} actors on an id already taken ({yielded} candidates given up to a rival "
          f"claimant), {new_s:.2f} s")
    assert len(old) == len(new) == N_ACTORS
    assert old_shared > 0, "the old derivation did not collide: the test no longer exercises the race"
    assert new_shared == 0 and all(LO <= i <= HI for i in new)
