from __future__ import annotations

import threading

from common.messages import Episodes, MessageError
from common.rejections import Rejections, guarded


def test_counts_by_reason_and_logs_each_reason_once():
    lines: list[str] = []
    r = Rejections("replay", log=lines.append)
    for _ in range(3):
        r.error("episodes", MessageError("actions: beyond the bound", reason="actions.range"))
    r.reject("episodes", "obs.shape", "obs: shape (1, 2)")
    assert r.total == 4 and r.counts() == {"episodes.actions.range": 3, "episodes.obs.shape": 1}
    assert len(lines) == 2 and "actions.range" in lines[0] and "obs.shape" in lines[1]
    assert r.stats_values() == {"rejected": 4, "rejected.episodes.actions.range": 3, "rejected.episodes.obs.shape": 1}
    assert r.count("episodes.") == 4 and r.count("weights.") == 0


def test_guarded_callback_counts_and_carries_on():
    lines: list[str] = []
    r = Rejections("actor", log=lines.append)
    seen = []

    def callback(payload):
        if payload == b"boom":
            raise ZeroDivisionError("a bug of ours")
        seen.append(Episodes.decode(payload))

    cb = guarded(callback, r, "episodes")
    for p in (b"junk", b"boom", b"boom"):
        assert cb(p) is None
    assert r.counts() == {"episodes.msgpack": 1, "episodes.internal": 2}


def test_thread_safe_counts():
    r = Rejections("x", log=lambda line: None)
    threads = [threading.Thread(target=lambda: [r.reject("m", "a", "t") for _ in range(1000)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert r.total == 4000
