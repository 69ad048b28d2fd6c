"""A bystander on one host of a multi-host test: it joins the run's Zenoh network like `coop status` and records, with
wall-clock times, what reaches that host, into a JSON file the test reads (rewritten atomically every 0.2 s):

- every `Episodes` message: [time, policy_version, episodes in it, sender, seq] per actor id (decoded with the real
  decoder; a resent message appears again, with the same sender and seq);
- every `Weights` message: [time, policy_version];
- every liveliness change: [time, role, ident, alive];
- every component's latest `Stats` (its values and when they arrived).

    python -m tests.multihost.observer --run-id RUN --connect tcp/10.77.0.1:7447 --out observed.json

It stops on SIGTERM / SIGINT, writes the file a last time and exits 0. Wall-clock times (`time.time()`) because the
test compares them with events it caused from another process on the same machine.
"""

from __future__ import annotations

import argparse
import threading
import time

from common.config import ZenohConfig
from common.durable import atomic_write_json
from common.messages import (
    Episodes,
    MessageError,
    Stats,
    Weights,
    key_alive_all,
    key_episodes_all,
    key_stats_all,
    key_weights,
)
from common.transport import install_stop_handlers, open_session


class Record:
    """What the observer heard, guarded by one lock (Zenoh calls back from its own threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.episodes: dict[str, list[list]] = {}
        self.weights: list[list] = []
        self.alive: list[list] = []
        self.stats: dict[str, dict] = {}
        self.errors: dict[str, int] = {}

    def _error(self, what: str) -> None:
        with self.lock:
            self.errors[what] = self.errors.get(what, 0) + 1

    def on_episodes(self, sample) -> None:
        t = time.time()
        try:
            eps = Episodes.decode(sample.payload.to_bytes())
        except MessageError:
            self._error("episodes")
            return
        with self.lock:
            self.episodes.setdefault(str(eps.actor_id), []).append([t, eps.policy_version, eps.n, eps.sender, eps.seq])

    def on_weights(self, sample) -> None:
        t = time.time()
        try:
            w = Weights.decode(sample.payload.to_bytes())
        except MessageError:
            self._error("weights")
            return
        with self.lock:
            self.weights.append([t, w.policy_version])

    def on_stats(self, sample) -> None:
        t = time.time()
        parts = str(sample.key_expr).split("/")  # coop/<run>/stats/<role>/<ident>
        try:
            values = Stats.decode(sample.payload.to_bytes()).values
        except MessageError:
            self._error("stats")
            return
        with self.lock:
            self.stats[f"{parts[3]}/{parts[4]}"] = {"t": t, "values": values}

    def on_alive(self, sample) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")  # coop/<run>/alive/<role>/<ident>
        with self.lock:
            self.alive.append([time.time(), parts[3], parts[4], sample.kind == zenoh.SampleKind.PUT])

    def dump(self) -> dict:
        with self.lock:
            return {
                "t": time.time(),
                "episodes": {k: list(v) for k, v in self.episodes.items()},
                "weights": list(self.weights),
                "alive": list(self.alive),
                "stats": dict(self.stats),
                "errors": dict(self.errors),
            }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-id", required=True)
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--out", required=True, help="JSON file to (re)write")
    p.add_argument("--every-s", type=float, default=0.2)
    args = p.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    rec = Record()
    with open_session(ZenohConfig(connect=args.connect)) as session:
        subs = [
            session.declare_subscriber(key_episodes_all(args.run_id), rec.on_episodes),
            session.declare_subscriber(key_weights(args.run_id), rec.on_weights),
            session.declare_subscriber(key_stats_all(args.run_id), rec.on_stats),
            session.liveliness().declare_subscriber(key_alive_all(args.run_id), rec.on_alive, history=True),
        ]
        try:
            while True:
                atomic_write_json(args.out, rec.dump(), fsync=False)
                if stop.wait(args.every_s):
                    break
        finally:
            for s in subs:
                s.undeclare()
    atomic_write_json(args.out, {**rec.dump(), "closed": True}, fsync=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
