"""A flooding insider against a real replay server (issue 29): a client with an actor's credentials sends well-formed
FetchReach episodes flat out beside an honest, real actor process. The honest actor's episodes keep being admitted;
the flood is held to its token bucket and to the samples-per-insert limiter enforced at the server, counted by reason;
the run's env-step count (what the learner counts against its budget) is only what was admitted."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import zenoh

from actors.actor import ActorProcess
from common.config import resolve
from common.envs import make_env
from common.messages import Episodes, key_episodes
from tests.conftest import wait_until
from tests.integration.test_trust_zenoh import RUN, Run

ENV = "FetchReach-v4"
FLOOD_ID = 9
FLOOD_S = 4.0


def _real_round(n: int = 2) -> Episodes:
    """`n` FetchReach episodes of random actions: well-formed and plausible in every field."""
    env = make_env(ENV)
    rng = np.random.default_rng(0)
    obs, ag, dg, acts = [], [], [], []
    for i in range(n):
        o, _ = env.reset(seed=i)
        eo, ea, ed, eac = [o["observation"]], [o["achieved_goal"]], [], []
        for _ in range(env.spec.max_episode_steps):
            a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            ed.append(o["desired_goal"])
            o, *_ = env.step(a)
            eo.append(o["observation"])
            ea.append(o["achieved_goal"])
            eac.append(a)
        obs.append(eo), ag.append(ea), dg.append(ed), acts.append(eac)
    env.close()
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return Episodes(FLOOD_ID, 0, f(obs), f(ag), f(dg), f(acts), np.zeros(n, np.float32), np.full(n, -50.0, np.float32))


def _cfgs(**replay):
    return resolve(["run", "env", "zenoh", "actor", "replay"], None, {
        "run": {"start_timeout_s": 120.0},
        "env": {"env": ENV},
        "actor": {"actor_id": 0, "envs_per_actor": 2, "max_held_episodes": 20, "stats_every_s": 0.2,
                  "ack_timeout_s": 2.0, "weights_wait_s": 0.0},
        "replay": {"min_size_to_sample": 100, **replay},
    })


class Flood:
    """Puts `eps` (renumbered each time, as a sender that gives up every earlier seq) flat out from `session`."""

    def __init__(self, session: zenoh.Session, eps: Episodes) -> None:
        self.pub = session.declare_publisher(key_episodes(RUN, eps.actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self.eps, self.sent, self.stop = eps, 0, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            self.sent += 1
            self.pub.put(dataclasses.replace(self.eps, sender=4242, seq=self.sent, resend_from=self.sent).encode())

    def run_for(self, seconds: float, run: Run) -> float:
        """Flood for `seconds`; returns the seconds from its start until the replay server has handled it all."""
        wait_until(lambda: self.pub.matching_status.matching, what="the flood's publisher to match")
        heard0 = run.server.episode_messages
        t0 = time.monotonic()
        self.thread.start()
        self.stop.wait(seconds)
        self.stop.set()
        self.thread.join(timeout=10)
        last = [-1, time.monotonic()]

        def handled() -> bool:  # everything it put was handled (the server hears nothing new for a second)
            n = run.server.episode_messages
            if n != last[0]:
                last[:] = [n, time.monotonic()]
            return n - heard0 >= self.sent or time.monotonic() - last[1] > 1.0

        wait_until(handled, timeout=180, interval=0.1, what="the flood handled")
        return time.monotonic() - t0


def _with_actor(run: Run, cfgs, body) -> None:
    stop = threading.Event()
    actor = ActorProcess(cfgs, run.session("actor"), RUN, stop)
    thread = threading.Thread(target=actor.run, daemon=True)
    thread.start()
    try:
        body(actor)
    finally:
        stop.set()
        thread.join(timeout=60)
        actor.close()


def test_a_flood_is_held_to_its_token_bucket_and_the_honest_actor_keeps_being_admitted(tmp_path, fetch):
    spec, rfn = fetch
    cfgs = _cfgs(samples_per_insert=0.0, actor_env_steps_per_s=1000.0)  # 20 episodes/s each; burst 24 episodes
    flood_round = _real_round()
    with Run(tmp_path, spec, replay_cfg=cfgs["replay"], reward=rfn) as run:
        svc = run.svc

        def body(actor: ActorProcess) -> None:
            wait_until(lambda: svc.share.admitted(0) >= 4, timeout=120, what="the honest actor's first episodes")
            flood = Flood(run.session("actor"), flood_round)
            oversize = dataclasses.replace(_real_round(3), sender=4243, seq=1, resend_from=1)
            flood.pub.put(oversize.encode())  # more episodes than envs_per_actor in one message
            honest_before = svc.share.admitted(0)
            elapsed = flood.run_for(FLOOD_S, run)
            wait_until(lambda: svc.share.admitted(0) >= honest_before + 8, timeout=60,
                       what="the honest actor's episodes during and after the flood")
            flood_steps = svc.share.admitted(FLOOD_ID) * spec.horizon
            counts = svc.rejections.counts()
            print(f"flood: {flood.sent} messages in {elapsed:.1f} s, {svc.share.admitted(FLOOD_ID)} episodes admitted "
                  f"({flood_steps} env steps); honest: {svc.share.admitted(0)} admitted, "
                  f"{svc.share.refused(0)} refused; rejected {counts}")
            assert flood_steps <= 24 * spec.horizon + 1000.0 * elapsed  # the bucket's allowance
            assert counts["episodes.rate.actor"] >= flood.sent // 2 and counts["episodes.n.range"] == 1
            # nothing else refused but seq.ahead: a refused message moves no seq (validation comes before the table), so
            # the flooder's seq runs ahead of its contiguous one between two admitted messages, by as many messages as
            # the server drains in the bucket's refill time; past max_held_episodes that is seq.ahead (a queue drained
            # in a burst on a loaded machine gets there)
            assert set(counts) - {"episodes.seq.ahead"} == {"episodes.rate.actor", "episodes.n.range"}
            assert svc.share.refused(0) == 0  # none of the honest actor's
            assert svc.inserted == (svc.share.admitted(0) + svc.share.admitted(FLOOD_ID)) * spec.horizon
            assert svc.status().env_steps == svc.inserted  # the learner's env-step count: admitted episodes only

        _with_actor(run, cfgs, body)


def test_the_limiter_is_enforced_at_the_server_so_a_flood_cannot_spend_the_budget(tmp_path, fetch):
    """A learner stand-in samples at a fixed pace; the flood, unbucketed, is held to the limiter: inserted
    transitions stay within the ratio's tolerance plus what each actor may land while it is closed."""
    spec, rfn = fetch
    cfgs = _cfgs(samples_per_insert=4.0, samples_per_insert_tolerance=100.0, actor_env_steps_per_s=0.0)
    flood_round = _real_round()
    with Run(tmp_path, spec, replay_cfg=cfgs["replay"], reward=rfn) as run:
        svc = run.svc
        sampling = threading.Event()

        def learner() -> None:  # 64 rows every 50 ms: 1,280 samples/s, inserts allowed at 320 transitions/s
            while not sampling.is_set():
                svc.sample(64, timeout=0.05)
                sampling.wait(0.05)

        sampler = threading.Thread(target=learner, daemon=True)
        sampler.start()

        def body(actor: ActorProcess) -> None:
            wait_until(lambda: svc.share.admitted(0) >= 4, timeout=120, what="the honest actor's first episodes")
            flood = Flood(run.session("actor"), flood_round)
            honest_before = svc.share.admitted(0)
            elapsed = flood.run_for(FLOOD_S, run)
            wait_until(lambda: svc.share.admitted(0) >= honest_before + 4, timeout=60,
                       what="the honest actor's episodes during and after the flood")
            counts = svc.rejections.counts()
            rc = cfgs["replay"]
            with svc._lock:
                inserted, samples, spells = svc.inserted, svc.samples, svc._closed_spells
            credit = (2 * rc.actor_burst_episodes + spells * 2 * 2 * rc.max_episodes_per_message) * spec.horizon
            lead = inserted - rc.min_size_to_sample - samples / rc.samples_per_insert
            print(f"flood: {flood.sent} messages in {elapsed:.1f} s, {svc.share.admitted(FLOOD_ID)} episodes admitted; "
                  f"honest: {svc.share.admitted(0)}; inserted {inserted}, samples {samples}, lead {lead:.0f} "
                  f"transitions, {spells} closed spells; rejected {counts}")
            assert lead <= rc.samples_per_insert_tolerance + credit
            # refused while the limiter is closed; once a window of its seqs was refused, as too far ahead
            assert counts["episodes.flow.closed"] + counts.get("episodes.seq.ahead", 0) >= flood.sent // 2
            assert svc.share.refused(0) == 0  # none of the honest actor's
            assert svc.status().env_steps == inserted < flood.sent * 2 * spec.horizon // 10

        try:
            _with_actor(run, cfgs, body)
        finally:
            sampling.set()
            sampler.join(timeout=10)


def test_absurd_episodes_from_an_insider_are_refused_by_reason_and_a_real_actors_pass(tmp_path, fetch):
    """Tighter bounds by meaning, over real Zenoh with an actor's password: a real actor's rounds pass FetchReach's
    per-dimension ranges and goal checks; observations at +-9e3 (within the old one-for-all 1e4), a moving desired
    goal and an achieved goal that is not the gripper's position are refused, each by its reason."""
    from common.envs.bounds import env_bounds

    spec, rfn = fetch
    cfgs = _cfgs(samples_per_insert=0.0)
    with Run(tmp_path, spec, replay_cfg=cfgs["replay"], reward=rfn, bounds=env_bounds(ENV)) as run:
        svc = run.svc
        actor = ActorProcess(cfgs, run.session("actor"), RUN, threading.Event())
        try:
            honest = [actor.collect() for _ in range(2)]
        finally:
            actor.close()
        absurd = []
        for sign in (1.0, -1.0):
            e = dataclasses.replace(honest[0], obs=np.full_like(honest[0].obs, 9e3 * sign))
            absurd.append(dataclasses.replace(e, achieved_goal=e.obs[:, :, :3].copy()))
        moving = honest[1].desired_goal.copy()
        moving[:, 25:] += 0.1
        absurd.append(dataclasses.replace(honest[1], desired_goal=moving))
        absurd.append(dataclasses.replace(honest[1], achieved_goal=honest[1].achieved_goal + 0.05))
        pub = run.session("actor").declare_publisher(key_episodes(RUN, honest[0].actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, what="the insider's publisher to match")
        for e in absurd + honest:
            pub.put(e.encode())
        wait_until(lambda: svc.rejected == 4 and svc.buffer.episodes_inserted == 4, what="all six handled")
        assert svc.rejections.counts() == {"episodes.obs.env_range": 2, "episodes.desired_goal.varies": 1,
                                           "episodes.achieved_goal.mismatch": 1}
        assert np.abs(svc.buffer.obs[: svc.buffer.n_episodes]).max() < 10  # none of it stored, so none normalised
