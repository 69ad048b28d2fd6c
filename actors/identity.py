"""The id of an actor started without --actor-id, taken without a central authority.

Candidates are hashed from a claimant name (the Zenoh session id and a random nonce: `derived_actor_id`, pure). The
ids of live actors (their liveliness tokens ``coop/<run>/alive/actor/<id>``) are skipped, but two actors that start
at the same moment do not see each other's alive token yet, and with hashing alone two of 128 such actors take the
same id with probability about 12%. So an id is claimed before it is used (`claim_actor_id`):

    declare a liveliness token on coop/<run>/claim/actor/<id>/<claimant>
    ask for every claim on that id (a liveliness query issued after the declaration)
    only ours: the id is taken; another claimant's too: withdraw ours, skip the id, try the next candidate

Why a collision cannot survive: of two claimants of one id, A and B, say the hub learns of A's token first. B's
query leaves B after B's declaration, so it reaches the hub after A's token did, and B sees A and yields. Hence at
least one of any two racing claimants yields; when both see each other, both yield and each moves on to its own next
candidate (the two hashed sequences differ), which costs a retry and never a duplicate. The argument needs the two
claims to meet where they are ordered: the hub of the run (a router, every component its client, as deployed), or a
peer that both are connected to.

The claim token is kept for the actor's life, beside its alive token: a holder that dropped its claim once its alive
token was up would be invisible to a later claimant whose alive query came before that alive token and whose claim
query came after the drop. Explicit ids (--actor-id) are not claimed: they are the operator's (``coop train`` passes
0..N-1, below AUTO_ACTOR_ID_MIN, where derived ids never go).
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Collection
from dataclasses import dataclass

import zenoh

from common.messages import MAX_ACTOR_ID, MessageError, key_alive_all, key_claim, key_claims
from common.validation import actor_ident

AUTO_ACTOR_ID_MIN = 1024  # derived ids: [1024, MAX_ACTOR_ID]; 0..1023 are left to explicit ids (`coop train`: 0..N-1)
MAX_CLAIMS = 256  # claims one actor makes before it gives up (each costs one liveliness query, bounded by its timeout)


def derived_actor_id(name: str, skip: Collection[int], lo: int = AUTO_ACTOR_ID_MIN, hi: int = MAX_ACTOR_ID) -> int:
    """The first candidate hashed from `name` (attempt 0, 1, ...) in [lo, hi] that is not in `skip` (held by a live
    actor, or given up to another claimant); after 64 skipped candidates, the next id not skipped from the first one
    on. Distinct names start from independent candidates, so actors that know nothing of each other rarely even try
    the same id."""
    span = hi - lo + 1
    first = None
    for attempt in range(64):
        h = int.from_bytes(hashlib.blake2b(f"{name}/{attempt}".encode(), digest_size=8).digest(), "little")
        cand = lo + h % span
        first = cand if first is None else first
        if cand not in skip:
            return cand
    for k in range(span):
        cand = lo + (first - lo + k) % span
        if cand not in skip:
            return cand
    raise RuntimeError(f"actor_id: all {span} derivable ids [{lo}, {hi}] are held by live actors or claimed")


def session_salt(zid: str) -> int:
    """A 64-bit number from the Zenoh session id, mixed into the seeds of an actor with a derived id: an id freed by a
    dead actor and taken again by a later one does not bring back its predecessor's episodes."""
    return int.from_bytes(hashlib.blake2b(zid.encode(), digest_size=8, person=b"coop-seed").digest(), "little")


def live_actor_ids(session: zenoh.Session, run_id: str, timeout_s: float = 2.0) -> set[int]:
    """The ids of the run's live actors, from their liveliness tokens (one query, bounded by `timeout_s`)."""
    ids: set[int] = set()
    for reply in session.liveliness().get(key_alive_all(run_id, "actor"), timeout=timeout_s):
        if reply.ok is not None:
            try:
                ids.add(actor_ident(str(reply.ok.key_expr)))
            except MessageError:
                pass  # a token that is no actor's holds no id
    return ids


def rival_claimants(names: Collection[str], claimant: str) -> set[str]:
    """The claimants of an id other than `claimant`, from the last chunks of the claim tokens a query returned (our own
    token comes back too, once from the session itself and once through the hub)."""
    return set(names) - {claimant}


@dataclass
class Claim:
    """An actor id taken by `claim_actor_id`. `token` is the claim's liveliness token: keep it (undeclare it, or close
    the session) for as long as the id is in use."""

    actor_id: int
    claimant: str  # "<zid>-<nonce>": the last chunk of the claim's key
    token: zenoh.LivelinessToken
    live: int  # actors alive in the run when the claim began
    yielded: int  # candidates given up because another claimant was seen on them


def claim_actor_id(session: zenoh.Session, run_id: str, lo: int = AUTO_ACTOR_ID_MIN, hi: int = MAX_ACTOR_ID,
                   timeout_s: float = 2.0) -> Claim:
    """Take an id in [lo, hi] that no live actor holds and no other claimant is taking (the module's docstring: the
    protocol and why it holds). RuntimeError when MAX_CLAIMS claims all met a rival, or every id is held."""
    claimant = f"{session.zid()}-{secrets.token_hex(4)}"  # the nonce: two actors on one session claim apart too
    live = live_actor_ids(session, run_id, timeout_s)
    skip = set(live)
    yielded = 0
    for _ in range(MAX_CLAIMS):
        try:
            cand = derived_actor_id(claimant, skip, lo, hi)
        except RuntimeError:
            if skip == live:
                raise
            skip = set(live)  # every free id was given up to a rival once; those that both yielded are free again
            continue
        token = session.liveliness().declare_token(key_claim(run_id, cand, claimant))
        names, complete = [], True
        for reply in session.liveliness().get(key_claims(run_id, cand), timeout=timeout_s):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            else:
                complete = False  # a failed query (a timeout) saw nothing for sure: yield as if a rival were there
        if complete and not rival_claimants(names, claimant):
            return Claim(cand, claimant, token, len(live), yielded)
        token.undeclare()
        skip.add(cand)
        yielded += 1
    raise RuntimeError(f"actor_id: {MAX_CLAIMS} claims in [{lo}, {hi}] each met another claimant; pass --actor-id")
