"""Where the learner's batches come from: the interface, an in-process source and a Zenoh source with prefetch.

Call loop: ``batch, status = source.next_batch(timeout)``; ``None`` means nothing arrived in time (the rate limiter
is holding sampling back, or no replay server is up yet).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Protocol

import zenoh

from common.envs import EnvSpec
from common.messages import BATCH_FIELDS, NORM_FIELDS, Batches, BatchRequest, MessageError, ReplayStatus, key_sample
from common.policy_lag import LagSummary
from common.rejections import Rejections
from common.transport import via_shared_memory
from common.validation import check_batches

Batch = dict  # name -> np.ndarray [B, ...] for name in BATCH_FIELDS


class BatchSource(Protocol):
    """All the learner asks of where its batches come from (it probes nothing else)."""

    norm_rows: int  # normaliser rows of new episodes asked for with each batch (0: none; LearnerConfig.norm_rows_per_reply)
    n_step: int  # the n of the n-step returns asked for (1: one-step transitions)
    gamma: float  # their discount (n_step > 1)
    rejections: Rejections  # what the source turned away, by reason (the learner's Stats publish it)

    def next_batch(self, timeout: float) -> tuple[Batch, ReplayStatus] | None: ...

    def transport_values(self) -> dict[str, int]:
        """Figures of how batches travel, for the learner's Stats ({} when they do not travel)."""
        ...

    def rng_state(self) -> dict | None:
        """The sampler's RNG state when it lives in this process (a checkpoint keeps it), else None."""
        ...

    def set_rng_state(self, state: dict) -> None: ...

    def close(self) -> None: ...


def _split(batches: Batches) -> list[tuple[Batch, ReplayStatus]]:
    """A reply's batches, one by one, each with the reply's status; the reply's policy-lag window and its normaliser
    rows (`norm_obs`, `norm_goal`, when asked for) go with the first only, so that a learner folding every status it
    trains on counts each window once, and each row once."""
    n = batches.rewards.shape[0]
    rest = batches.status.with_lag(LagSummary()) if n > 1 else batches.status
    parts = [({k: getattr(batches, k)[i] for k in BATCH_FIELDS}, batches.status if i == 0 else rest) for i in range(n)]
    if batches.discounts is not None:  # n-step returns: each batch its rows' discounts
        for i, (batch, _) in enumerate(parts):
            batch["discounts"] = batches.discounts[i]
    if batches.norm_obs is not None and n:
        parts[0][0].update({k: getattr(batches, k) for k in NORM_FIELDS})
    return parts


class Sampler(Protocol):
    """What the in-process source needs of a replay service (`replay_server.service.ReplayService` is one)."""

    def sample(
        self, batch_size: int, n_batches: int, timeout: float, norm_rows: int = 0, n_step: int = 1, gamma: float = 0.0
    ) -> Batches | None: ...


class InProcessBatchSource:
    """Samples straight from a `ReplayService` in the same process (two-process mode, tests, baselines); the
    learner reaches it only through the `Sampler` protocol, so learner/ does not import replay_server/. With
    `norm_rows` > 0 each batch also brings up to that many normaliser rows of new episodes (keys norm_obs, norm_goal);
    with `n_step` > 1, n-step returns discounted by `gamma` (key discounts)."""

    def __init__(self, service: Sampler, batch_size: int, norm_rows: int = 0, n_step: int = 1, gamma: float = 0.0) -> None:
        self.service = service
        self.batch_size = batch_size
        self.norm_rows = norm_rows
        self.n_step, self.gamma = n_step, gamma
        self.rejections = Rejections("learner")  # nothing to turn away in process; kept for the interface

    def transport_values(self) -> dict[str, int]:
        return {}

    def next_batch(self, timeout: float) -> tuple[Batch, ReplayStatus] | None:
        b = self.service.sample(self.batch_size, 1, timeout=timeout, norm_rows=self.norm_rows, n_step=self.n_step,
                                gamma=self.gamma)
        return None if b is None else _split(b)[0]

    def rng_state(self) -> dict | None:
        """The in-process sampler's RNG state, for the learner's checkpoint (None if the service keeps none)."""
        fn = getattr(self.service, "rng_state", None)
        return fn() if callable(fn) else None

    def set_rng_state(self, state: dict | None) -> None:
        fn = getattr(self.service, "set_rng_state", None)
        if state is not None and callable(fn):
            fn(state)

    def close(self) -> None:
        pass


class ZenohBatchSource:
    """Keeps `prefetch` requests in flight to the replay server's queryable, so an update never waits on a round
    trip; decoded batches wait in a bounded queue. A prefetch thread never dies of a reply: whatever is wrong with one
    (undecodable, invalid, an error of ours handling it) is counted by reason in `rejections` and the thread asks
    again. With `norm_rows` > 0 each reply also asks for up to that many normaliser rows of new episodes (they come
    with the reply's first batch, keys norm_obs and norm_goal); with `n_step` > 1 it asks for n-step returns discounted
    by `gamma` (key discounts)."""

    def __init__(
        self, session: zenoh.Session, run_id: str, batch_size: int, batches_per_reply: int = 2, prefetch: int = 2,
        query_timeout_s: float = 5.0, rejections: Rejections | None = None, spec: EnvSpec | None = None,
        max_abs_value: float = 1e4, norm_rows: int = 0, n_step: int = 1, gamma: float = 0.0,
    ) -> None:
        self.session = session
        # With `spec`, every reply is validated against the run (`common.validation.check_batches`).
        self.spec, self.max_abs_value = spec, max_abs_value
        self.batch_size, self.batches_per_reply = batch_size, batches_per_reply
        self.key = key_sample(run_id)
        self.norm_rows = norm_rows
        self.n_step, self.gamma = n_step, gamma
        self.request = BatchRequest(batch_size, batches_per_reply, norm_rows, n_step, gamma).encode()
        self.query_timeout_s = query_timeout_s
        self._ready: queue.Queue = queue.Queue(maxsize=max(2, prefetch * batches_per_reply))
        self._stop = threading.Event()
        self.rejections = rejections or Rejections("learner")
        self.refusals = 0  # error replies other than 'wait': the replay server rejected our request
        self.waits = 0  # 'wait' replies: the rate limiter held sampling back
        self.empty_waits = 0  # next_batch calls that found no batch ready (the learner waited for data)
        self.replies = 0
        self.replies_via_shm = 0  # of those, how many arrived in Zenoh shared memory
        self._threads = [threading.Thread(target=self._fetch, name=f"prefetch-{i}", daemon=True) for i in range(prefetch)]
        for t in self._threads:
            t.start()

    @property
    def bad_replies(self) -> int:
        return self.rejections.count("batches.")

    def _fetch(self) -> None:
        while not self._stop.is_set():
            got = False
            try:
                replies = self.session.get(self.key, payload=self.request, timeout=self.query_timeout_s)
                for reply in replies:
                    got = True
                    self._take(reply)
            except zenoh.ZError:
                if self._stop.is_set():
                    return
            except Exception as e:  # noqa: BLE001 - the thread must outlive any reply
                self.rejections.reject("batches", "internal", f"{type(e).__name__}: {e}")
                got = False
            if not got:
                # No replay server answered (not up yet): back off instead of spinning.
                self._stop.wait(0.05)

    def _take(self, reply: zenoh.Reply) -> None:
        """One reply: batches into the queue, a 'wait', or a refusal; a bad one is counted, never raised."""
        if reply.ok is None:
            text = _err_text(reply)
            if text == "wait":  # the server already held the query for its rate-limit wait
                self.waits += 1
            else:
                self.refusals += 1
                self.rejections.reject("batch_request", "refused", f"the replay server answered {text[:300]!r}")
                self._stop.wait(0.05)  # a refusal comes at once: do not spin on it
            return
        self.replies += 1
        if via_shared_memory(reply.ok.payload):
            self.replies_via_shm += 1
        try:
            parts = _split(self.check(Batches.decode(reply.ok.payload.to_bytes())))
        except MessageError as e:
            self.rejections.error("batches", e)
            return
        for part in parts:
            while not self._stop.is_set():
                try:
                    self._ready.put(part, timeout=0.2)
                    break
                except queue.Full:
                    continue

    def check(self, batches: Batches) -> Batches:
        """A decoded reply, validated against the run when the source knows its spec; raises MessageError."""
        if self.spec is not None:
            check_batches(batches, self.spec, self.batch_size, self.batches_per_reply, self.max_abs_value)
        return batches

    def transport_values(self) -> dict[str, int]:
        """Batch replies taken so far, and how many of them arrived in Zenoh shared memory."""
        return {"batch_replies": self.replies, "batch_replies_via_shm": self.replies_via_shm}

    def rng_state(self) -> dict | None:
        return None  # the sampler's RNG lives in the replay server (its snapshot keeps it)

    def set_rng_state(self, state: dict) -> None:
        pass

    def next_batch(self, timeout: float) -> tuple[Batch, ReplayStatus] | None:
        try:
            return self._ready.get_nowait()
        except queue.Empty:
            self.empty_waits += 1
        try:
            return self._ready.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self, timeout: float = 2.0) -> None:
        """Stop prefetching. Waits at most `timeout` seconds in all: a query still in flight (its replay server was
        killed) ends with the session, and the threads are daemons."""
        self._stop.set()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))


def _err_text(reply: zenoh.Reply) -> str:
    try:
        return reply.err.payload.to_string()
    except Exception:  # noqa: BLE001 - not UTF-8
        return "<undecodable error reply>"
