"""A live `coop train` FetchReach run against an outside peer and buggy insiders.

The insiders hold the run's own credentials (read from RUN_DIR/zenoh/), so access control lets their messages
through: absurd but finite values, wrong shapes and types, a huge batch request, spoofed control, stats, weights and
liveliness. Every one must be counted as rejected by its receiver, by reason, and the run must still learn. The
outsider (no credentials) and an actor's credentials used for the learner's job get nothing through. Meanwhile:
nothing of the run listens beyond loopback, its secrets are owner-only, and a second learner is refused.
"""

from __future__ import annotations

import contextlib
import os
import stat
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
import zenoh

from common.compat import tomllib
from common.config import ZenohConfig
from common.messages import (
    BatchRequest,
    Control,
    Episodes,
    Stats,
    Weights,
    key_alive,
    key_control,
    key_episodes,
    key_sample,
    key_stats,
    key_stats_all,
    key_weights,
)
from common.transport import open_session
from common.trust import role_config, to_json5, write_private
from tests.conftest import wait_until
from tests.e2e.helpers import bound_sockets, final_row, is_loopback, processes_mentioning

pytestmark = pytest.mark.timeout(400)

OBS, GOAL, ACT, T = 10, 3, 4, 50  # FetchReach-v4
COOP = [sys.executable, "-m", "coop"]
ABSURD = 134  # observations and goals at +-9e3: the attack that ended a run at 0.0 success


def _episodes(**over) -> bytes:
    rng = np.random.default_rng(0)
    e = Episodes(0, 0, rng.uniform(-1, 1, (1, T + 1, OBS)).astype(np.float32), np.zeros((1, T + 1, GOAL), np.float32),
                 np.zeros((1, T, GOAL), np.float32), rng.uniform(-1, 1, (1, T, ACT)).astype(np.float32),
                 np.zeros(1, np.float32), np.full(1, -50.0, np.float32))
    raw = {k: v for k, v in over.items() if k.startswith("raw_")}
    for k, v in over.items():
        if not k.startswith("raw_"):
            setattr(e, k, v)
    payload = e.encode()
    if raw:
        obj = msgpack.unpackb(payload, raw=False)
        obj.update({k[4:]: v for k, v in raw.items()})
        payload = msgpack.packb(obj, use_bin_type=True)
    return payload


def _weights(version: int, obs_dim: int = OBS, **over) -> bytes:
    rng = np.random.default_rng(1)
    dims = [obs_dim + GOAL, 16, ACT]
    layers = [(rng.standard_normal((o, i)).astype(np.float32) * 0.1, np.zeros(o, np.float32)) for i, o in zip(dims[:-1], dims[1:], strict=True)]
    w = Weights(version, layers, np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32), np.zeros(GOAL, np.float32),
                np.ones(GOAL, np.float32))
    raw = over.pop("raw", {})
    for k, v in over.items():
        setattr(w, k, v)
    payload = w.encode()
    if raw:
        obj = msgpack.unpackb(payload, raw=False)
        obj.update(raw)
        payload = msgpack.packb(obj, use_bin_type=True)
    return payload


class StatsWatch:
    """The latest stats values of each component of the run, heard with the run's 'status' credentials."""

    def __init__(self, session, run_id: str) -> None:
        self.latest: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_stats_all(run_id), self._on)

    def _on(self, sample) -> None:
        role, ident = str(sample.key_expr).split("/")[-2:]
        try:
            values = Stats.decode(sample.payload.to_bytes()).values
        except Exception:  # noqa: BLE001 - the insiders' spoofed stats reach us too
            return
        with self._lock:
            self.latest[f"{role}/{ident}"] = values

    def get(self, who: str) -> dict:
        with self._lock:
            return dict(self.latest.get(who, {}))

    def rejected(self, who: str) -> dict[str, int]:
        return {k[len("rejected."):]: v for k, v in self.get(who).items() if k.startswith("rejected.")}


EXPECT = {
    "replay/0": {
        "episodes.actions.range": 20, "episodes.obs.range": 1, "episodes.desired_goal.range": 1,
        "episodes.obs.mismatch": 1, "episodes.actions.mismatch": 1, "episodes.policy_version.ahead": 1,
        "episodes.policy_version.range": 1, "episodes.actor_id.type": 1, "episodes.obs.non_finite": 1,
        "episodes.obs.dtype": 1, "episodes.obs.shape": 1, "episodes.msgpack": 1, "episodes.success.range": 1,
        # issue 29's measured attack: well-formed, finite, within the old one-for-all 1e4, absurd for FetchReach
        "episodes.obs.env_range": ABSURD,
        "batch_request.batch_size.range": 1, "batch_request.n_batches.range": 1, "batch_request.msgpack": 1,
        "batch_request.batch_size.type": 1, "control.msgpack": 1, "control.reason.type": 1,
        "learner_stats.policy_version.range": 1, "learner_stats.policy_version.ahead": 1,
        "learner_stats.values.type": 1,
        # the replay server reads only the weights' header (their incarnation and version, its policy-lag
        # reference): the buggy learner's version 2**62, its jump of 10**6, its far-future incarnation and its
        # non-msgpack message; the layers are the actors' to check
        "weights.policy_version.range": 1, "weights.policy_version.ahead": 1, "weights.incarnation.ahead": 1,
        "weights.msgpack": 1,
        # it hears actors' liveliness (an id's token gone frees it for a new sender): the bogus token, once
        "liveliness.ident.range": 1,
    },
    "actor/0": {
        "weights.policy_version.range": 1, "weights.obs_std.range": 1, "weights.layers.mismatch": 1,
        "weights.policy_version.ahead": 1, "weights.incarnation.ahead": 1, "weights.layers.range": 1, "weights.msgpack": 1,
        "weights.clip_obs.range": 1, "control.msgpack": 1, "control.reason.type": 1,
        "replay_stats.insert_allowed.type": 2, "replay_stats.values.type": 1,
    },
    "learner/0": {"liveliness.ident.range": 1},
}


def _publisher(session, key):
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    wait_until(lambda: pub.matching_status.matching, timeout=30, what=f"a subscriber of {key}")
    return pub


def _attack(sessions: dict, run_id: str, learner_version: int, actor_version: int, incarnation: int) -> zenoh.LivelinessToken:
    """Everything the outsider and the insiders send, once; returns the bogus actor liveliness token. `incarnation`:
    the run's learner's, so the buggy learner's weights are measured against the versions the actors hold."""
    out, actor, learner, replay = (sessions[k] for k in ("outsider", "actor", "learner", "replay"))
    # The outsider, no credentials: its link is refused, none of this arrives.
    out.put(key_control(run_id), Control("stop", "outsider").encode())
    out.put(key_episodes(run_id, 0), _episodes(actions=np.full((1, T, ACT), 1e30, np.float32)))
    # An actor's credentials doing the learner's job: access control drops it at the hub.
    actor.put(key_control(run_id), Control("stop", "an actor").encode())
    actor.put(key_control(run_id), Control("explode").encode())  # would count control.command.unknown
    actor.put(key_weights(run_id), _weights(learner_version + 1, max_action=2.0))  # would count max_action.mismatch
    # A buggy actor (the actor's credentials): episodes.
    pub = _publisher(actor, key_episodes(run_id, 0))
    for _ in range(20):  # the measured attack: finite, well-formed, absurd
        pub.put(_episodes(actions=np.full((1, T, ACT), 1e30, np.float32)))
    for i in range(ABSURD):  # plausible shapes, |value| 9e3 < 1e4: only FetchReach's own ranges stop them
        v = 9e3 * (1 if i % 2 else -1)
        pub.put(_episodes(obs=np.full((1, T + 1, OBS), v, np.float32), achieved_goal=np.full((1, T + 1, GOAL), v, np.float32),
                          desired_goal=np.full((1, T, GOAL), v, np.float32)))
    for payload in (
        _episodes(obs=np.full((1, T + 1, OBS), 1e30, np.float32)),
        _episodes(desired_goal=np.full((1, T, GOAL), 1e6, np.float32)),
        _episodes(obs=np.zeros((1, T + 1, OBS + 1), np.float32)),
        _episodes(obs=np.zeros((1, T, OBS), np.float32), achieved_goal=np.zeros((1, T, GOAL), np.float32),
                  desired_goal=np.zeros((1, T - 1, GOAL), np.float32), actions=np.zeros((1, T - 1, ACT), np.float32)),
        _episodes(policy_version=learner_version + 10**7),
        _episodes(raw_policy_version=2**62),
        _episodes(raw_actor_id="x"),
        _episodes(obs=np.full((1, T + 1, OBS), np.nan, np.float32)),
        _episodes(raw_obs={"dtype": ["<f4"], "shape": [1, T + 1, OBS], "data": b""}),
        _episodes(raw_obs={"dtype": "<f4", "shape": [0, 2**62, 2**62], "data": b""}),
        b"\xc1 not msgpack",
        _episodes(success=np.full(1, 5.0, np.float32)),
    ):
        pub.put(payload)
    token = actor.liveliness().declare_token(key_alive(run_id, "actor", "evil"))  # no actor's id
    # A buggy learner (the learner's credentials): requests, weights, control, stats.
    for req in (BatchRequest(65536, 64).encode(), BatchRequest(256, 64).encode(), b"\xc1",
                msgpack.packb({"v": 1, "type": "batch_request", "batch_size": "256", "n_batches": 1})):
        replies = list(learner.get(key_sample(run_id), payload=req, timeout=10.0))
        assert len(replies) == 1 and replies[0].ok is None, "a bad request was served"
        assert replies[0].err.payload.to_string().startswith("bad request")
    wpub = _publisher(learner, key_weights(run_id))
    inc = {"incarnation": incarnation}
    for payload in (
        _weights(2**62, **inc),
        _weights(actor_version + 1, obs_std=np.zeros(OBS, np.float32), **inc),
        _weights(actor_version + 1, obs_dim=OBS + 1, **inc),
        _weights(actor_version + 10**6, **inc),  # would freeze the actors on it
        _weights(actor_version + 1, incarnation=2**62),  # a learner "started" in 2039: would hide every real one
        _weights(actor_version + 1, layers=[(np.full((16, OBS + GOAL), 1e30, np.float32), np.zeros(16, np.float32)),
                                            (np.zeros((ACT, 16), np.float32), np.zeros(ACT, np.float32))], **inc),
        b"\xc1",
        _weights(actor_version + 1, raw={"clip_obs": float("inf")}, **inc),
    ):
        wpub.put(payload)
    cpub = _publisher(learner, key_control(run_id))
    cpub.put(b"\xc1")
    cpub.put(msgpack.packb({"v": 1, "type": "control", "command": "stop", "reason": 7}))
    lpub = _publisher(learner, key_stats(run_id, "learner"))
    for values in ({"policy_version": "7"}, {"policy_version": learner_version + 10**6}, {"policy_version": [1]}):
        lpub.put(msgpack.packb({"v": 1, "type": "stats", "role": "learner", "ident": "0", "values": values}))
    # A buggy replay server (the replay server's credentials): flow control.
    rpub = _publisher(replay, key_stats(run_id, "replay"))
    for values in ({"insert_allowed": "false"}, {"insert_allowed": 0}, {"insert_allowed": {"x": 1}}):
        rpub.put(msgpack.packb({"v": 1, "type": "stats", "role": "replay", "ident": "0", "values": values}))
    return token


def test_outside_peer_and_buggy_insiders_do_not_wreck_the_run(tmp_path):
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1", COOP_PROGRESS="plain")
    train = subprocess.Popen(
        [*COOP, "train", "--env", "FetchReach-v4", "--total-env-steps", "5000", "--eval-every", "1000",
         "--eval-episodes", "20", "--run-dir", str(run_dir), "--seed", "1", "--log-every-s", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(train.stdout.readline, "")), daemon=True)
    reader.start()
    second = None
    try:
        wait_until(lambda: (run_dir / "endpoint.txt").exists() or train.poll() is not None, timeout=60,
                   what="endpoint.txt (written after the run's zenoh files)")
        assert train.poll() is None, "".join(lines)
        # The run's secrets: owner-only.
        zdir = run_dir / "zenoh"
        assert stat.S_IMODE(zdir.stat().st_mode) == 0o700
        for p in [run_dir / "zenoh.json5", *zdir.iterdir()]:
            assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        hub = (run_dir / "endpoint.txt").read_text().strip()
        run_id = tomllib.loads((run_dir / "config.toml").read_text())["run"]["run_id"]
        passwords = dict(line.split(":", 1) for line in (zdir / "users.txt").read_text().split())
        with contextlib.ExitStack() as stack:
            status = stack.enter_context(open_session(ZenohConfig(zenoh_config=str(run_dir / "zenoh.json5"))))
            watch = StatsWatch(status, run_id)
            wait_until(lambda: watch.get("learner/0").get("policy_version", 0) >= 1
                       and watch.get("actor/0").get("policy_version", 0) >= 1 and watch.get("replay/0"),
                       timeout=120, interval=0.2, what="learner, replay server and actor up, the actor with weights")
            # Run isolation: a second learner with the run's own credentials is refused.
            second = subprocess.Popen(
                [*COOP, "learner", "--run-id", run_id, "--zenoh-config", str(zdir / "learner.json5"), "--env",
                 "FetchReach-v4", "--run-dir", str(tmp_path / "second")],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            )
            # Nothing of the run listens beyond loopback (the hub listens on 127.0.0.1; the others are its clients).
            pids = [int(p.split(":")[0]) for p in processes_mentioning(str(run_dir)) if " train " not in p]
            assert len(pids) >= 3
            sockets = {pid: bound_sockets(pid) for pid in pids}
            assert any(s for s in sockets.values()), sockets
            assert all(is_loopback(addr) for socks in sockets.values() for _, addr in socks), sockets
            # The attack.
            sessions = {"outsider": stack.enter_context(open_session(ZenohConfig(connect=[hub])))}
            for role in ("actor", "learner", "replay"):
                write_private(tmp_path / f"{role}.json5", to_json5(role_config(role, passwords[role], [hub])))
                sessions[role] = stack.enter_context(open_session(ZenohConfig(zenoh_config=str(tmp_path / f"{role}.json5"))))
            token = _attack(sessions, run_id, watch.get("learner/0")["policy_version"], watch.get("actor/0")["policy_version"],
                            watch.get("learner/0")["incarnation"])

            def all_counted() -> bool:
                return all(watch.rejected(who) == want for who, want in EXPECT.items())

            try:
                wait_until(all_counted, timeout=60, interval=0.2, what="every bad message counted by its receiver")
            except AssertionError:
                raise AssertionError({who: watch.rejected(who) for who in EXPECT}) from None
            token.undeclare()
            counted = {who: sum(watch.rejected(who).values()) for who in EXPECT}
        out, _ = second.communicate(timeout=120)
        assert second.returncode == 1 and "already has a live learner" in out, out[-2000:]
        assert train.wait(timeout=300) == 0, "".join(lines)[-3000:]
        reader.join(timeout=10)
        last = final_row(run_dir)
        assert last["env_steps"] >= 5000 and last["actors_alive"] == 1
        assert last["replay_rejected"] == sum(EXPECT["replay/0"].values())
        print(f"\nrejections counted {counted}; final eval success {last['eval_success']}, env steps {last['env_steps']}")
        assert last["eval_success"] >= 0.9, f"final eval success {last['eval_success']}"
        assert processes_mentioning(str(run_dir)) == []
    except Exception as e:  # say what the run was doing: its output and the components' logs
        logs = "".join(f"\n--- {f.name}:\n" + "\n".join(f.read_text(errors="replace").splitlines()[-15:])
                       for f in sorted((run_dir / "logs").glob("*.log"))) if (run_dir / "logs").exists() else ""
        raise AssertionError(f"{type(e).__name__}: {e}\n--- coop train:\n{''.join(lines)[-3000:]}{logs}") from e
    finally:
        for p in (train, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=30)

