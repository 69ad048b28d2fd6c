"""Authentication and access control with Zenoh's own mechanisms, on real sessions over loopback.

The hub (the replay server's session, in router mode, as `coop train` runs it) admits only the run's users
(`transport/auth/usrpwd`) or certificates (mutual TLS) and enforces the run's access control by role
(`common.trust.access_control`); the components are its clients.
"""

from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from actors.identity import claim_actor_id
from common.config import ReplayConfig, ZenohConfig
from common.messages import (
    Ack,
    BatchRequest,
    Control,
    Stats,
    key_ack,
    key_alive,
    key_alive_all,
    key_claim,
    key_claims,
    key_control,
    key_episodes,
    key_sample,
    key_stats,
    key_weights,
    key_weights_latest,
)
from common.transport import free_tcp_port, open_session
from common.trust import (
    deploy_configs,
    hub_config,
    new_passwords,
    role_config,
    to_json5,
    users_file_text,
    write_private,
)
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import holds_for, make_episodes, require_tool, sparse_reward, wait_until
from tests.unit.test_messages import _weights

RUN = "trust"
REPO = Path(__file__).resolve().parents[2]


class Run:
    """A secured hub with a replay server on it, and the files of every role."""

    def __init__(self, tmp: Path, spec, tls: bool = False, replay_cfg: ReplayConfig | None = None, reward=None,
                 bounds=None) -> None:
        self.dir = tmp
        self.bounds = bounds
        self.replay_cfg = replay_cfg or ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0, max_batch_size=64)
        self.reward = reward or sparse_reward()
        self.ep = f"{'tls/localhost' if tls else 'tcp/127.0.0.1'}:{free_tcp_port()}"
        self.spec = spec
        self.stack = contextlib.ExitStack()
        if tls:
            cfgs = deploy_configs(cert_dir=str(tmp / "certs"), router=self.ep.split("/", 1)[1])
            cfgs["router"]["listen"]["endpoints"] = [self.ep]
            cfgs["router"]["access_control"] = hub_config([], "", "replay", "", RUN)["access_control"]
            hub = cfgs.pop("router")
        else:
            pw = new_passwords()
            write_private(tmp / "users.txt", users_file_text(pw))
            hub = hub_config([self.ep], str(tmp / "users.txt"), "replay", pw["replay"], RUN)
            cfgs = {role: role_config(role, pw[role], [self.ep]) for role in pw}
        write_private(tmp / "hub.json5", to_json5(hub))
        for role, cfg in cfgs.items():
            write_private(tmp / f"{role}.json5", to_json5(cfg))

    def __enter__(self) -> Run:
        self.hub = self.stack.enter_context(open_session(ZenohConfig(zenoh_config=str(self.dir / "hub.json5"), mode="router")))
        self.svc = ReplayService(self.spec, self.replay_cfg, self.reward, bounds=self.bounds)
        self.server = ReplayServer(self.hub, RUN, self.svc, stats_every_s=0.2)
        self.stack.callback(self.server.close)
        return self

    def __exit__(self, *exc) -> None:
        self.stack.close()

    def session(self, role: str | None, **over):
        """A client with `role`'s credentials; None: a peer with no credentials at all, connecting to the hub."""
        cfg = ZenohConfig(connect=[self.ep], **over) if role is None else ZenohConfig(
            zenoh_config=str(self.dir / f"{role}.json5"), **over)
        return self.stack.enter_context(open_session(cfg, client_connect_timeout_s=2.0))


def _deliver_and_listen(run: Run, outsider) -> None:
    """What an outsider tries: an episode, a stop, listening to the weights and stats; then the run's own traffic,
    which must get through (so the outsider's absence of effect is not a dead network)."""
    got: list[str] = []
    subs = [outsider.declare_subscriber(k, lambda s: got.append(str(s.key_expr))) for k in (key_weights(RUN), key_stats(RUN, "replay"))]

    def outsider_tries() -> None:
        outsider.put(key_episodes(RUN, 0), make_episodes(2, run.spec.horizon).encode())
        outsider.put(key_control(RUN), Control("stop", "outsider").encode())

    outsider_tries()
    learner, actor = run.session("learner"), run.session("actor")
    actor_got: list[int] = []
    actor.declare_subscriber(key_weights(RUN), lambda s: actor_got.append(1))
    pub = actor.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: pub.matching_status.matching, what="the actor's publisher to match the replay server")
    pub.put(make_episodes(1, run.spec.horizon, seed=1).encode())
    wait_until(lambda: run.svc.buffer.episodes_inserted >= 1, what="the actor's episode")

    def weights_reach_actor() -> bool:
        learner.put(key_weights(RUN), _weights(obs_dim=4, goal_dim=3).encode())
        return bool(actor_got)

    wait_until(weights_reach_actor, interval=0.1, what="the learner's weights at the actor")
    # The run's own traffic flows now; the outsider tries again, and for a window in which its messages would have
    # arrived (the actor's took well under it) and the replay server's stats (every 0.2 s) would have reached it, the
    # replay server holds only the actor's episode, nothing was even rejected (refused at the link, not at decode), no
    # stop, and the outsider heard neither weights (the learner's go on) nor stats.
    outsider_tries()

    def nothing_else() -> bool:
        learner.put(key_weights(RUN), _weights(obs_dim=4, goal_dim=3).encode())
        return (run.svc.buffer.episodes_inserted == 1 and run.svc.rejected == 0 and not run.server.stop_event.is_set()
                and got == [])

    holds_for(nothing_else, duration=1.5, interval=0.1, what="nothing from or to the outsider")
    for s in subs:
        s.undeclare()


def test_without_credentials_no_episode_no_weights_no_stop(tmp_path, tiny_spec):
    with Run(tmp_path, tiny_spec) as run:
        with pytest.raises(RuntimeError, match="could not open"):  # a client is refused at once
            run.session(None, mode="client")
        _deliver_and_listen(run, run.session(None))  # a peer opens, but its link is refused: nothing flows


def test_a_wrong_password_is_refused(tmp_path, tiny_spec):
    with Run(tmp_path, tiny_spec) as run:
        bad = role_config("actor", "not-the-password", [run.ep])
        bad["mode"] = "peer"
        write_private(tmp_path / "bad.json5", to_json5(bad))
        _deliver_and_listen(run, run.stack.enter_context(open_session(ZenohConfig(zenoh_config=str(tmp_path / "bad.json5")))))


def test_an_actors_credentials_cannot_publish_weights_or_control_or_sample(tmp_path, tiny_spec):
    with Run(tmp_path, tiny_spec) as run:
        actor, other_actor, learner, status = (run.session(r) for r in ("actor", "actor", "learner", "status"))
        heard: dict[str, list] = {"weights": [], "control": [], "replay_stats": [], "alive": []}
        other_actor.declare_subscriber(key_weights(RUN), lambda s: heard["weights"].append(s.payload.to_bytes()))
        other_actor.declare_subscriber(key_control(RUN), lambda s: heard["control"].append(s.payload.to_bytes()))
        status.declare_subscriber(key_stats(RUN, "replay"), lambda s: heard["replay_stats"].append(s.payload.to_bytes()))
        status.liveliness().declare_subscriber(key_alive_all(RUN), lambda s: heard["alive"].append(str(s.key_expr)), history=True)
        spoofed = _weights(obs_dim=4, goal_dim=3)
        spoofed.policy_version = 99
        run.svc.insert(make_episodes(3, tiny_spec.horizon))
        # The actor tries everything that is not its job.
        actor.put(key_weights(RUN), spoofed.encode())
        actor.put(key_control(RUN), Control("stop", "actor").encode())
        actor.put(key_stats(RUN, "replay"), Stats("replay", "0", {"insert_allowed": False}).encode())
        token = actor.liveliness().declare_token(key_alive(RUN, "learner"))
        assert list(actor.get(key_sample(RUN), payload=BatchRequest(8, 1).encode(), timeout=2.0)) == []
        # The learner may do its job: its weights and a stop reach the other actor, its requests are served.
        replies = list(learner.get(key_sample(RUN), payload=BatchRequest(8, 1).encode(), timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        def replay_stats_arrive() -> bool:
            run.server.publish_stats()
            return len(heard["replay_stats"]) >= 2

        wait_until(replay_stats_arrive, interval=0.1, what="the replay server's own stats at the status view")
        good = _weights(obs_dim=4, goal_dim=3)

        def learner_weights_arrive() -> bool:
            learner.put(key_weights(RUN), good.encode())
            return bool(heard["weights"])

        wait_until(learner_weights_arrive, interval=0.1, what="the learner's weights")
        assert all(w == good.encode() for w in heard["weights"])  # never the actor's version 99
        wait_until(lambda: run.svc.learner_version == good.policy_version, what="the replay server to follow them")
        assert heard["control"] == [] and not run.server.stop_event.is_set()
        assert all(Stats.decode(p).values["insert_allowed"] is True for p in heard["replay_stats"])
        assert key_alive(RUN, "learner") not in heard["alive"]  # the actor cannot pose as the learner
        assert run.svc.samples == 8  # only the learner's request moved the rate limiter
        learner.put(key_control(RUN), Control("stop", "learner").encode())
        wait_until(lambda: run.server.stop_event.is_set() and heard["control"], what="the learner's stop")
        token.undeclare()


def test_mutual_tls_admits_only_certificates_of_the_runs_ca(tmp_path, tiny_spec):
    require_tool("openssl", "COOP_REQUIRE_OPENSSL", "deploy/make_test_ca.sh makes the test CA with it")
    subprocess.run([str(REPO / "deploy" / "make_test_ca.sh"), str(tmp_path / "certs")], check=True, capture_output=True)
    subprocess.run([str(REPO / "deploy" / "make_test_ca.sh"), str(tmp_path / "other"), "actor"], check=True, capture_output=True)
    with Run(tmp_path, tiny_spec, tls=True) as run:
        actor = run.session("actor")
        pub = actor.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, what="the TLS actor to match the replay server")
        pub.put(make_episodes(1, tiny_spec.horizon).encode())
        wait_until(lambda: run.svc.buffer.episodes_inserted == 1, what="an episode over TLS")
        # no client certificate, or one signed by another CA: refused
        for name, tls in (("nocert", {"root_ca_certificate": str(tmp_path / "certs" / "ca.pem")}),
                          ("foreign", {"root_ca_certificate": str(tmp_path / "certs" / "ca.pem"),
                                       "connect_certificate": str(tmp_path / "other" / "actor.pem"),
                                       "connect_private_key": str(tmp_path / "other" / "actor-key.pem")})):
            cfg = role_config("actor", None, [run.ep])
            cfg["transport"] = {"link": {"tls": tls}}
            write_private(tmp_path / f"{name}.json5", to_json5(cfg))
            with pytest.raises(RuntimeError, match="could not open"):
                with open_session(ZenohConfig(zenoh_config=str(tmp_path / f"{name}.json5")), client_connect_timeout_s=2.0):
                    pass
        # the actor's certificate still cannot stop the run: access control by common name
        actor.put(key_control(RUN), Control("stop").encode())
        learner = run.session("learner")
        assert len(list(learner.get(key_sample(RUN), payload=BatchRequest(8, 1).encode(), timeout=5.0))) == 1
        assert not run.server.stop_event.is_set() and np.isfinite(run.svc.samples)


def test_deploy_configs_a_router_between_every_role(tmp_path, tiny_spec):
    """deploy/zenoh/*.json5 as shipped (only certificate paths and the port changed): a `coop router` with the access
    control of every run, and replay, learner, actor as its TLS clients."""
    require_tool("openssl", "COOP_REQUIRE_OPENSSL", "deploy/make_test_ca.sh makes the test CA with it")
    from learner.batch_source import ZenohBatchSource

    subprocess.run([str(REPO / "deploy" / "make_test_ca.sh"), str(tmp_path / "certs")], check=True, capture_output=True)
    router = f"localhost:{free_tcp_port()}"
    for name, cfg in deploy_configs(cert_dir=str(tmp_path / "certs"), router=router).items():
        if name == "router":
            cfg["listen"]["endpoints"] = [f"tls/{router}"]  # loopback only, for the test
        write_private(tmp_path / f"{name}.json5", to_json5(cfg))
    z = lambda role: ZenohConfig(zenoh_config=str(tmp_path / f"{role}.json5"))  # noqa: E731
    with contextlib.ExitStack() as stack:
        stack.enter_context(open_session(z("router")))
        replay, learner, actor = (stack.enter_context(open_session(z(r), client_connect_timeout_s=10.0))
                                  for r in ("replay", "learner", "actor"))
        svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0), sparse_reward())
        server = ReplayServer(replay, RUN, svc, stats_every_s=0.2)
        stack.callback(server.close)
        pub = actor.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, what="the actor's publisher to match through the router")
        pub.put(make_episodes(2, tiny_spec.horizon).encode())
        wait_until(lambda: svc.buffer.episodes_inserted == 2, what="episodes through the router")
        source = ZenohBatchSource(learner, RUN, batch_size=8, batches_per_reply=1, prefetch=1)
        stack.callback(source.close)
        assert source.next_batch(timeout=10.0) is not None  # the learner queries, the replay server answers
        assert list(actor.get(key_sample(RUN), payload=BatchRequest(8, 1).encode(), timeout=2.0)) == []
        got = []
        actor.declare_subscriber(key_weights(RUN), lambda s: got.append(1))
        actor.put(key_control(RUN), Control("stop").encode())

        def weights_arrive() -> bool:
            learner.put(key_weights(RUN), _weights(obs_dim=4, goal_dim=3).encode())
            return bool(got)

        wait_until(weights_arrive, interval=0.1, what="the learner's weights at the actor, through the router")
        # the replay role may subscribe to the weights (their version is its policy-lag reference)
        wait_until(lambda: svc.learner_version == 7, what="the weights' version at the replay server")
        assert not server.stop_event.is_set()
        # a late actor asks for the newest weights; the learner answers through the router
        newest = _weights(obs_dim=4, goal_dim=3).encode()
        learner.declare_queryable(key_weights_latest(RUN), lambda q: q.reply(key_weights_latest(RUN), newest))
        wait_until(lambda: [r.ok.payload.to_bytes() for r in actor.get(key_weights_latest(RUN), timeout=2.0)
                            if r.ok is not None] == [newest], interval=0.1, what="the newest weights, asked for")


def test_a_second_learner_or_replay_server_of_a_live_run_refuses_to_start(zenoh_pair, tiny_spec):
    from common.transport import ensure_sole

    hub, other, _ = zenoh_pair
    ensure_sole(other, RUN, "replay")  # nobody yet: fine
    svc = ReplayService(tiny_spec, ReplayConfig(), sparse_reward())
    server = ReplayServer(hub, RUN, svc)
    token = hub.liveliness().declare_token(key_alive(RUN, "learner"))
    try:
        for role in ("replay", "learner"):  # once the tokens have reached the other peer
            wait_until(lambda r=role: list(other.liveliness().get(key_alive(RUN, r), timeout=1.0)), what="tokens")
            with pytest.raises(RuntimeError, match=f"already has a live {role}"):
                ensure_sole(other, RUN, role)
        ensure_sole(other, "another-run", "learner")  # run ids keep runs apart
    finally:
        token.undeclare()
        server.close()
    wait_until(lambda: not list(other.liveliness().get(key_alive(RUN, "replay"), timeout=1.0)), what="the token gone")
    ensure_sole(other, RUN, "replay")


def test_a_status_view_hears_every_components_publisher(tmp_path, tiny_spec):
    """A client's publisher drops what no subscriber it knows of wants: the hub must tell each role of the status
    views' subscriptions (with and without the run id), or a role's stats reach nobody."""
    with Run(tmp_path, tiny_spec) as run:
        status = run.session("status")
        heard: dict[str, set] = {"run": set(), "any": set()}
        status.declare_subscriber(f"coop/{RUN}/stats/**", lambda s: heard["run"].add(str(s.key_expr).split("/")[3]))
        status.declare_subscriber("coop/*/stats/**", lambda s: heard["any"].add(str(s.key_expr).split("/")[3]))
        pubs = {role: run.session(role).declare_publisher(key_stats(RUN, role)) for role in ("actor", "learner")}

        def all_heard() -> bool:
            run.server.publish_stats()
            for role, pub in pubs.items():
                pub.put(Stats(role, "0", {"x": 1}).encode())
            return heard["run"] == heard["any"] == {"actor", "learner", "replay"}

        wait_until(all_heard, interval=0.1, what="every role's stats at the status view")


def test_actors_may_ask_for_the_newest_weights_and_only_the_learner_may_answer(tmp_path, tiny_spec):
    """weights/latest: an actor's query reaches the learner's queryable and its reply comes back; the same queryable
    declared with an actor's, the replay server's or a status view's credentials answers nobody; a status view may
    not ask. Actors also hear the learner's and each other's liveliness (the start-up wait, derived ids)."""
    with Run(tmp_path, tiny_spec) as run:
        actor, other_actor, learner, status, replay = (
            run.session(r) for r in ("actor", "actor", "learner", "status", "replay"))
        forged = _weights(obs_dim=4, goal_dim=3)
        forged.policy_version = 99
        key = key_weights_latest(RUN)
        for impostor in (other_actor, status, replay):
            impostor.declare_queryable(key, lambda q: q.reply(key, forged.encode()))
        good = _weights(obs_dim=4, goal_dim=3).encode()
        learner.declare_queryable(key, lambda q: q.reply(key, good))
        answers: list[bytes] = []

        def answered() -> bool:
            replies = actor.get(key, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE)  # every answer
            answers[:] = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
            return bool(answers)

        wait_until(answered, interval=0.1, what="the learner's answer to the actor")
        assert answers == [good]  # one answer, the learner's; never the impostors' version 99
        asker = run.session("status")  # not the impostor status session: its own queryable would answer it locally
        assert [r.ok for r in asker.get(key, timeout=1.0) if r.ok is not None] == []
        tokens = [learner.liveliness().declare_token(key_alive(RUN, "learner")),
                  other_actor.liveliness().declare_token(key_alive(RUN, "actor", 4242))]
        wait_until(lambda: len([r for r in actor.liveliness().get(key_alive(RUN, "learner"), timeout=1.0) if r.ok]) == 1,
                   what="the learner's token at the actor")
        wait_until(lambda: {str(r.ok.key_expr) for r in actor.liveliness().get(key_alive_all(RUN, "actor"), timeout=1.0)
                            if r.ok} == {key_alive(RUN, "actor", 4242)}, what="the other actor's token")
        for t in tokens:
            t.undeclare()


def test_actors_claim_ids_through_the_hub_and_only_actors_may_claim(tmp_path, tiny_spec):
    """A derived id's claim (actors.identity) goes through the secured hub: one actor's claim token reaches another
    actor, which then takes the other id of a two-id span; a claim token declared with the learner's, the replay
    server's or a status view's credentials reaches nobody and blocks no actor."""
    with Run(tmp_path, tiny_spec) as run:
        actor, other_actor = run.session("actor"), run.session("actor")
        first = claim_actor_id(actor, RUN, 2000, 2000)
        assert first.actor_id == 2000 and first.yielded == 0

        def claimants(session, actor_id: int) -> set[str]:
            return {str(r.ok.key_expr) for r in session.liveliness().get(key_claims(RUN, actor_id), timeout=1.0) if r.ok}

        wait_until(lambda: claimants(other_actor, 2000) == {key_claim(RUN, 2000, first.claimant)},
                   what="the first actor's claim at the other actor")
        assert claimants(other_actor, 2000) == {key_claim(RUN, 2000, first.claimant)}
        assert claim_actor_id(other_actor, RUN, 2000, 2001).actor_id == 2001
        forged = [run.session(r).liveliness().declare_token(key_claim(RUN, 2002, f"forged-{r}"))
                  for r in ("learner", "replay", "status")]
        holds_for(lambda: not claimants(actor, 2002), duration=1.0, interval=0.1, what="no forged claim at the actor")
        assert claim_actor_id(actor, RUN, 2002, 2002).actor_id == 2002
        for t in forged:
            t.undeclare()
        first.token.undeclare()


def test_acks_reach_their_actor_and_only_the_replay_server_may_put_them(tmp_path, tiny_spec):
    import dataclasses

    with Run(tmp_path, tiny_spec) as run:
        actor, other_actor = run.session("actor"), run.session("actor")
        acks: list[Ack] = []
        other_heard: list[bytes] = []
        actor.declare_subscriber(key_ack(RUN, 1), lambda s: acks.append(Ack.decode(s.payload.to_bytes())))
        other_actor.declare_subscriber(key_ack(RUN, 2), lambda s: other_heard.append(s.payload.to_bytes()))
        pub = actor.declare_publisher(key_episodes(RUN, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, what="the actor's publisher to match the replay server")
        eps = dataclasses.replace(make_episodes(1, tiny_spec.horizon, actor_id=1), sender=42, seq=1)

        def acked() -> bool:  # the subscription may reach the hub after the first put: resend, as an actor does
            pub.put(eps.encode())
            return bool(acks)

        wait_until(acked, interval=0.2, what="the replay server's ack at the actor")
        assert acks[0] == Ack(1, 42, 1, 1) and run.svc.buffer.episodes_inserted == 1  # resends were duplicates
        # another actor's credentials, the victim's id and sender, seq 2^62, a tiny invalid message: refused, no ack,
        # and the victim's next message is stored, not taken for a duplicate
        forged = dataclasses.replace(make_episodes(1, 2, actor_id=1), sender=42, seq=2**62)
        other_pub = other_actor.declare_publisher(key_episodes(RUN, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: other_pub.matching_status.matching, what="the other actor's publisher to match")
        other_pub.put(forged.encode())
        wait_until(lambda: run.svc.rejections.count("episodes.seq.ahead") == 1, what="the forged message refused")
        pub.put(dataclasses.replace(make_episodes(1, tiny_spec.horizon, seed=2, actor_id=1), sender=42, seq=2).encode())
        wait_until(lambda: acks[-1] == Ack(1, 42, 2, 2), what="the victim's next message acknowledged")
        assert run.svc.buffer.episodes_inserted == 2 and run.svc.duplicate_messages == len(acks) - 2
        for _ in range(5):  # an actor may not forge acks for another one (it would make it forget its episodes)
            actor.put(key_ack(RUN, 2), Ack(2, 7, 10**6).encode())
        eps2 = dataclasses.replace(make_episodes(1, tiny_spec.horizon, actor_id=2), sender=7, seq=1)
        other_actor.put(key_episodes(RUN, 2), eps2.encode())  # the replay server's ack on the same key reaches actor 2
        wait_until(lambda: other_heard, what="the replay server's ack at actor 2")
        assert [Ack.decode(p) for p in other_heard] == [Ack(2, 7, 1, 1)]
