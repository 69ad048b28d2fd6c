"""A training run across three hosts with real network hops between them (Linux network namespaces, veth pairs).

    sudo python -m pytest -q tests/multihost          # root: network namespaces; -s shows the progress lines

Host A (10.77.0.1, the hub: a bridge) runs `coop router` (listening on tcp/10.77.0.1:7447), `coop replay`,
`coop learner` and an observer (tests/multihost/observer.py: what reaches host A, with times); host B (10.77.0.2)
runs one `coop actor`, host C (10.77.0.3) one, and later a second. Every component is started by hand as in
deploy/README.md (`ip netns exec NS coop ...`, all connecting to A's address); the actors are clients of the router
(`--mode client`, as in deploy/zenoh/actor.json5), A's components peers. COOP_MULTIHOST_ACTOR_MODE=peer makes the
actors peers too, which then also link directly to A's components (Zenoh gossip): see "Across hosts" in
docs/design.md for what goes wrong after an outage that way. The actors on B and C have a /dev/shm of their own,
as separate machines would: every payload crosses the veth (`weights_via_shm` stays 0). These components run open (no
--zenoh-config, no credentials): acceptable here because the namespaces' network reaches nothing but themselves.

One run, in phases that build on each other: one test, `test_a_run_across_three_hosts_in_phases`, runs them in
order, each phase a function that returns what the later phases need (no state between tests); a failure names its
phase. A phase that only checks (2b, 4b: nothing after them uses what they see) does not stop the run: the test goes
on with the later phases and fails at the end naming every phase that failed. What each phase measured is printed as
"multihost measurements" at the end of the session:

1. training proceeds with the actors on B and C (the learner counts both alive; both actors' episodes reach A);
2. an actor started later on C: its episodes arrive -- and it should act with the current weights from its first
   episode (it fetches them from the learner's weights/latest queryable);
3. the learner is killed (SIGKILL) and restarted with `--resume`: the actors on B and C follow its new weights;
4. B's link is taken down for 20 s and brought back: B's actor reconnects by itself and the replay server's counts
   stay consistent -- and every episode B collected meanwhile arrives (B holds what it collects while cut off and
   resends what it put that the replay server did not acknowledge; replay drops the duplicates by sender and seq);
5. the learner is stopped (SIGTERM, as an operator ends a run): its stop message ends every component on every host,
   each exits 0, and the namespaces are removed (they are also removed, by the fixture, when anything fails).

Why the first learner publishes weights only once (`publish_every` 10^9): a late actor that gets weights only from a
broadcast would get them, today, from whichever broadcast happens to follow its start (every 20 updates: a fraction
of a second), which hides whether a new actor can get the *current* weights at all. With one broadcast, at the
learner's start, long before the late actor exists, only a late-join mechanism (a cache or a query) can give it
weights. The restarted learner of phase 3 publishes every 20 updates, as usual.

Budgets: FetchReach-v4, 2 environments per actor, a 64-unit network, the rate limiter off (samples_per_insert 0)
so that actors never wait for the learner and the timings measure the network and the components, not flow control.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import time

import pytest

from tests.conftest import wait_until
from tests.e2e.helpers import processes_mentioning
from tests.multihost.cluster import Cluster
from tests.multihost.conftest import MEASURED
from tests.multihost.netns import Hosts, list_namespaces, remove_stale

RUN_ID = "mh"
ENVS_PER_ACTOR = 2
HORIZON = 50  # FetchReach
B, C, LATE = 1, 2, 3  # actor ids: on host B, on host C, the late one on host C
OUTAGE_S = 20.0
# The actors are clients of the router, as in deploy/zenoh/actor.json5; COOP_MULTIHOST_ACTOR_MODE=peer runs them as
# peers instead (deploy/README.md's first example), where Zenoh also links them directly to A's components.
ACTOR_MODE = os.environ.get("COOP_MULTIHOST_ACTOR_MODE", "client")
T = 180.0  # bound of every wait for a process to come up or a message to cross (a loaded 2-core machine)

CONFIG = {
    "run": {"total_env_steps": 100_000_000, "eval_every": 1_000_000_000, "eval_episodes": 2, "log_every_s": 1.0,
            "start_timeout_s": 300.0},
    "env": {"env": "FetchReach-v4"},
    "actor": {"envs_per_actor": ENVS_PER_ACTOR, "stats_every_s": 0.5},
    "replay": {"capacity": 500_000, "samples_per_insert": 0.0, "snapshot": "off"},
    "learner": {"hidden": 64, "batch_size": 128, "checkpoint_every_s": 3.0, "publish_every": 1_000_000_000},
}

def say(line: str) -> None:
    print(f"[multihost] {line}", flush=True)


def measured(name: str, text: str) -> None:
    MEASURED[name] = text
    say(f"{name}: {text}")


# ---------------------------------------------------------------------------------------- reading what A heard
def first_arrivals(obs: dict, actor: int) -> list[list]:
    """[time, policy_version, n, sender, seq] of every episodes message from `actor` that reached A, each numbered
    message once (its first arrival: a resent one arrives again)."""
    seen, out = set(), []
    for e in obs["episodes"].get(str(actor), []):
        if e[4]:  # seq 0: not numbered, never resent
            if (e[3], e[4]) in seen:
                continue
            seen.add((e[3], e[4]))
        out.append(e)
    return out


def episodes(obs: dict, actor: int, after: float = 0.0) -> list[list]:
    """[time, policy_version, n, sender, seq] of every episodes message from `actor` first reaching A after `after`."""
    return [e for e in first_arrivals(obs, actor) if e[0] > after]


def episode_count(obs: dict, actor: int) -> int:
    """Episodes from `actor` that reached A, each once."""
    return sum(e[2] for e in first_arrivals(obs, actor))


def stats(obs: dict, role: str, ident: int | str = 0) -> dict:
    return obs["stats"].get(f"{role}/{ident}", {}).get("values", {})


def alive_since(obs: dict, role: str, ident: int | str, after: float) -> float | None:
    """When A first heard `role ident`'s liveliness token appear after `after` (None: not yet)."""
    return next((t for t, r, i, up in obs["alive"] if r == role and i == str(ident) and up and t > after), None)


def is_alive(obs: dict, role: str, ident: int | str) -> bool:
    """Whether `role ident`'s liveliness token is up, by the last change A heard."""
    return next((up for _, r, i, up in reversed(obs["alive"]) if r == role and i == str(ident)), False)


def versions_published(obs: dict, after: float = 0.0, before: float = float("inf")) -> list[int]:
    return [v for t, v in obs["weights"] if after < t <= before]


def replay_consistent(obs: dict) -> list[str]:
    """What is wrong with the replay server's counts (empty: nothing): rejections, counts that disagree with each
    other, or with the episodes A heard around the time of its stats."""
    rs = obs["stats"].get("replay/0")
    if rs is None:
        return ["no replay stats"]
    v, t = rs["values"], rs["t"]
    problems = []
    if v.get("rejected") != 0:
        problems.append(f"replay rejected {v.get('rejected')}: {v.get('last_reject_reason')!r}")
    if obs["errors"]:
        problems.append(f"observer could not decode {obs['errors']}")
    if v["env_steps"] != v["episodes"] * HORIZON:
        problems.append(f"env_steps {v['env_steps']} != {HORIZON} x episodes {v['episodes']}")
    if v["episodes"] != (v["episode_messages"] - v["duplicate_messages"]) * ENVS_PER_ACTOR:
        problems.append(f"episodes {v['episodes']} != {ENVS_PER_ACTOR} x (messages {v['episode_messages']} - "
                        f"duplicates {v['duplicate_messages']})")
    if v["episode_gaps"]:
        problems.append(f"replay saw {v['episode_gaps']} gaps in the actors' seqs")
    if v["size"] != v["env_steps"]:
        problems.append(f"size {v['size']} != env_steps {v['env_steps']} (capacity not reached)")
    # The replay server and the observer hear the same episodes on host A: its count at the time of its stats lies
    # between what A had heard half a second before and half a second after.
    heard = lambda until: sum(e[2] for a in obs["episodes"] for e in first_arrivals(obs, int(a))  # noqa: E731
                              if e[0] <= until)
    if not heard(t - 0.5) <= v["episodes"] <= heard(t + 0.5):
        problems.append(f"replay holds {v['episodes']} episodes; host A heard {heard(t - 0.5)}..{heard(t + 0.5)}")
    return problems


def wait(run: Cluster, cond, what: str, timeout: float = T) -> None:
    """wait_until with the components' logs in the failure message."""
    try:
        wait_until(cond, timeout=timeout, interval=0.2, what=what)
    except AssertionError as e:
        raise AssertionError(f"{e}\n{run.report()}") from None


# ---------------------------------------------------------------------------------------------------- the run
@pytest.fixture
def run(netns_possible, tmp_path_factory):
    stale = remove_stale()
    if stale:
        say(f"removed namespaces left by crashed sessions: {', '.join(stale)}")
    hosts = Hosts(("a", "b", "c"))
    cluster = None
    try:
        hosts.create()
        cluster = Cluster(hosts, tmp_path_factory.mktemp("multihost"), RUN_ID)
        cluster.write_config(CONFIG)
        ep = cluster.endpoint
        # --open-run: an unauthenticated listener beyond loopback is refused by default; these namespaces reach
        # nothing but each other (tests/multihost/netns.py)
        cluster.coop("router", "a", "router", "--listen", ep, "--open-run")
        cluster.start("observer", "a", [sys.executable, "-m", "tests.multihost.observer", "--run-id", RUN_ID,
                                        "--connect", ep, "--out", str(cluster.observed_path)])
        cluster.coop("replay", "a", "replay", "--connect", ep)
        wait(cluster, lambda: alive_since(cluster.observed(), "replay", 0, 0) is not None, "the replay server on A")
        cluster.actor("actor_b", "b", B, "--mode", ACTOR_MODE)
        cluster.actor("actor_c", "c", C, "--mode", ACTOR_MODE)
        wait(cluster, lambda: all(alive_since(cluster.observed(), "actor", a, 0) for a in (B, C)),
             "the actors on B and C")
        cluster.learner()  # after the actors: its one broadcast (publish_every 10^9) finds them subscribed
        wait(cluster, lambda: versions_published(cluster.observed()), "the learner's first weights")
        yield cluster
    finally:
        try:
            if cluster is not None:
                cluster.stop_all()
        finally:
            hosts.close()


# -------------------------------------------------------------------------------------------------- 1. training
def training_proceeds_with_actors_on_b_and_c(run: Cluster) -> None:
    def training():
        rows = run.metrics()
        return len(rows) >= 2 and rows[-1]["actors_alive"] == 2 and rows[-1]["updates"] > rows[-2]["updates"] > 0

    wait(run, training, "metrics rows with actors_alive 2 and updates growing")
    start = time.time()
    wait(run, lambda: all(len(episodes(run.observed(), a, start)) >= 3 for a in (B, C)),
         "episodes from B and C reaching A")
    obs = run.observed()
    assert not replay_consistent(obs), replay_consistent(obs)
    assert stats(obs, "replay")["episode_messages"] > 0
    for a in (B, C):  # each actor's stats crossed the link too; no payload went through shared memory
        assert stats(obs, "actor", a)["episodes"] > 0
        assert stats(obs, "actor", a)["weights_via_shm"] == 0
    rows = run.metrics()
    say(f"training: updates {rows[-1]['updates']:.0f}, replay episodes {stats(obs, 'replay')['episodes']}, "
        f"from B {episode_count(obs, B)}, from C {episode_count(obs, C)}, actors_alive {rows[-1]['actors_alive']:.0f}")


# ------------------------------------------------------------------------------------------------ 2. late actor
def a_late_actor_on_c_joins_and_its_episodes_arrive(run: Cluster) -> dict:
    """Returns what the late actor's first episode acted with: {"current", "first_version", "launched"}."""
    current = max(versions_published(run.observed()))
    late = run.actor("actor_late", "c", LATE, "--mode", ACTOR_MODE)
    wait(run, lambda: len(episodes(run.observed(), LATE)) >= 3, "the late actor's episodes reaching A")
    wait(run, lambda: run.metrics()[-1]["actors_alive"] == 3, "the learner counting 3 actors alive")
    obs = run.observed()
    t_alive = alive_since(obs, "actor", LATE, 0)
    first_t, first_version = episodes(obs, LATE)[0][:2]
    weighted = next((e for e in episodes(obs, LATE) if e[1] > 0), None)
    seen = {"current": current, "first_version": first_version, "launched": late.started}
    measured("late actor: launch -> liveliness seen on A", f"{t_alive - late.started:.1f} s")
    measured("late actor: launch -> first episode on A",
             f"{first_t - late.started:.1f} s, policy_version {first_version} (current: {current})")
    measured("late actor: wait for weights (launch -> first episode acted with weights)",
             f"{weighted[0] - late.started:.1f} s" if weighted else "no weights yet (none broadcast since it started)")
    own = re.search(r"holding weights version .*", late.tail(20000))  # the actor's own account, where it gives one
    if own:
        measured("late actor: its log", own.group(0))
    assert not replay_consistent(obs), replay_consistent(obs)
    return seen


def the_late_actor_acts_with_the_current_weights_from_its_first_episode(late: dict) -> None:
    assert late["first_version"] == late["current"] > 0, (
        f"first episode of the late actor: policy_version {late['first_version']}, current {late['current']}")


# ----------------------------------------------------------------------------------------- 3. learner restarted
def actors_on_b_and_c_follow_a_learner_killed_and_resumed(run: Cluster) -> None:
    ckpt = run.run_dir / "checkpoints" / "latest.pt"
    wait(run, ckpt.exists, "the learner's first checkpoint")
    old = set(versions_published(run.observed()))
    learner = run.procs["learner"]
    t_kill = time.time()
    learner.signal(signal.SIGKILL)
    assert learner.wait(30) == -signal.SIGKILL
    run.learner("--resume", "--publish-every", "20")  # the usual broadcasts from now on
    wait(run, lambda: set(versions_published(run.observed(), t_kill)) - old, "weights from the resumed learner")
    obs = run.observed()
    t_new = next(t for t, v in obs["weights"] if t > t_kill and v not in old)

    def new_episode(a: int, obs: dict):
        new = set(versions_published(obs, t_kill)) - old
        return next((e for e in episodes(obs, a, t_new) if e[1] in new), None)

    actors = (B, C, LATE)
    wait(run, lambda: all(new_episode(a, run.observed()) for a in actors),
         "episodes acted with the resumed learner's weights from every actor")
    obs = run.observed()
    follow = {a: new_episode(a, obs)[0] - t_new for a in actors}
    measured("learner restart: SIGKILL -> first weights of the resumed learner on A", f"{t_new - t_kill:.1f} s")
    measured("actors follow the resumed learner (its first weights -> first episode acted with them, on A)",
             ", ".join(f"{name} {follow[a]:.1f} s" for name, a in (("B", B), ("C", C), ("C late", LATE))))
    log = run.procs["learner"].tail(20000)
    assert "resuming from" in log, log
    wait(run, lambda: run.metrics()[-1]["actors_alive"] == 3, "the resumed learner counting 3 actors alive")
    for a in actors:  # weights crossed the links: no shared memory between hosts
        assert stats(obs, "actor", a)["weights_via_shm"] == 0
    assert not replay_consistent(obs), replay_consistent(obs)


# ------------------------------------------------------------------------------------------------ 4. link down
def b_reconnects_by_itself_after_its_link_is_down_for_20_s(run: Cluster) -> None:
    hosts = run.hosts
    start = time.time()
    wait(run, lambda: len(episodes(run.observed(), B, start)) >= 2, "B's actor producing")
    t_down = time.time()
    hosts.set_link("b", up=False)
    progress = []  # (time, learner updates, episodes A heard from C) while B is cut off: what the others did
    try:
        while time.time() - t_down < OUTAGE_S:  # the fault's duration, not a wait for a condition
            rows, obs = run.metrics(), run.observed()
            progress.append((time.time(), rows[-1]["updates"] if rows else 0, episode_count(obs, C)))
            time.sleep(0.5)
    finally:
        hosts.set_link("b", up=True)
    t_up = time.time()
    wait(run, lambda: episodes(run.observed(), B, t_up), "B's episodes after its link came back")
    wait(run, lambda: is_alive(run.observed(), "actor", B), "B's actor alive again on A")
    obs = run.observed()
    t_back = episodes(obs, B, t_up)[0][0]
    longest, since = 0.0, progress[0][0]  # the longest time the learner's update count stood still
    for (_, u0, _), (t1, u1, _) in zip(progress, progress[1:], strict=False):
        since = t1 if u1 != u0 else since
        longest = max(longest, t1 - since)
    put_by_stats, heard = stats(obs, "actor", B)["episodes"], episode_count(obs, B)
    measured("B link up -> B's first episode on A", f"{t_back - t_up:.1f} s")
    back = alive_since(obs, "actor", B, t_down)
    measured("B link up -> B's liveliness seen on A again",
             f"{back - t_up:.1f} s" if back and back > t_up else "it never went away")
    arrivals = [t_down] + [e[0] for e in episodes(obs, C, t_down) if e[0] <= t_up] + [t_up]
    c_gap = max(b - a for a, b in zip(arrivals, arrivals[1:], strict=False))
    measured("while B was cut off", f"the learner's updates stood still for {longest:.1f} s at most, C's episodes "
             f"stopped reaching A for {c_gap:.1f} s at most ({OUTAGE_S:.0f} s outage, actors in {ACTOR_MODE} mode)")
    # B's stats are published every stats_every_s, so A may already have heard episodes its last stats do not count:
    # the two counts side by side (every episode's arrival is checked, by seq, in the next part), not a difference.
    measured("B's episodes so far", f"{put_by_stats} put by its last stats on A, {heard} heard on A")
    assert run.procs["actor_b"].alive(), run.report(["actor_b"])
    # B follows the learner's weights again (broadcast every 20 updates)
    wait(run, lambda: any(e[1] >= max(versions_published(run.observed(), 0, t_up)) for e in
                          episodes(run.observed(), B, t_up)), "B acting with current weights again")
    wait(run, lambda: run.metrics()[-1]["actors_alive"] == 3, "the learner counting 3 actors alive again")
    obs = run.observed()
    assert not replay_consistent(obs), replay_consistent(obs)


def every_episode_b_collected_while_cut_off_arrives(run: Cluster) -> None:
    # B numbers its messages (seq 1, 2, ... of its sender nonce) and its stats say the last one it put: once every
    # one has arrived, A has heard each seq up to it -- none lost with the cut link -- and at least as many episodes
    # as B's stats say it sent. Resends of what replay already had are counted as duplicates there, not inserted.
    def missing(o: dict) -> list[int]:
        v = stats(o, "actor", B)
        heard = {e[4] for e in first_arrivals(o, B) if e[3] == v["sender"]}
        return sorted(set(range(1, v["last_seq"] + 1)) - heard)

    try:
        wait_until(lambda: (lambda o: not missing(o) and episode_count(o, B) >= stats(o, "actor", B)["episodes"])(
            run.observed()), timeout=90.0, interval=0.2, what="B's held and resent episodes")
    except AssertionError:
        obs = run.observed()
        raise AssertionError(f"B sent {stats(obs, 'actor', B)['episodes']} episodes (last seq "
                             f"{stats(obs, 'actor', B)['last_seq']}), A heard {episode_count(obs, B)}; seqs "
                             f"missing: {missing(obs)[:20]}") from None
    obs = run.observed()
    b, r = stats(obs, "actor", B), stats(obs, "replay")
    measured("B after the outage: resent / dropped / unacknowledged",
             f"{b['episodes_resent']} episodes resent ({b['messages_resent']} messages), {b['episodes_dropped']} "
             f"dropped, {b['episodes_unacked']} unacknowledged; replay: {r['duplicate_messages']} duplicate messages "
             f"({r['episodes_duplicate']} episodes) not inserted, {r['episode_gaps']} gaps")
    assert b["episodes_dropped"] == 0, b
    assert not replay_consistent(obs), replay_consistent(obs)


# --------------------------------------------------------------------------------------------------- 5. the end
def the_learner_stop_ends_every_host_cleanly(run: Cluster) -> None:
    run.procs["learner"].signal(signal.SIGTERM)
    codes = {}
    for name in ("learner", "replay", "actor_b", "actor_c", "actor_late"):
        codes[name] = run.procs[name].wait(60)
    run.procs["router"].signal(signal.SIGTERM)
    run.procs["observer"].signal(signal.SIGTERM)
    codes["router"] = run.procs["router"].wait(30)
    codes["observer"] = run.procs["observer"].wait(30)
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}\n{run.report()}"
    assert run.metrics()[-1]["final"] == 1
    obs = run.observed()
    assert obs.get("closed")
    for a in (C, LATE):  # never cut off: every episode they collected reached A (their last stats, sent at exit)
        assert episode_count(obs, a) == stats(obs, "actor", a)["episodes"], (a, stats(obs, "actor", a))
    assert processes_mentioning(str(run.config)) == []
    ours = set(run.hosts.ns.values())
    run.hosts.close()
    assert not ours & set(list_namespaces())


# ------------------------------------------------------------------------------------------------ the phases, in order
class Phases:
    """Runs the phases in order and names the one that failed. A phase with `goes_on=True` only checks (the later
    phases do not use what it sees): its failure is kept and the run goes on; `done()` fails naming all of them."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    @contextlib.contextmanager
    def __call__(self, name: str, goes_on: bool = False):
        say(f"phase {name}")
        try:
            yield
        except AssertionError as e:
            if not goes_on:
                raise AssertionError(f"phase {name}: {e}") from e
            self.failed.append(f"phase {name}: {e}")
            say(f"phase {name} FAILED (the run goes on): {e}")

    def done(self) -> None:
        assert not self.failed, "\n\n".join(self.failed)


# The whole run in one test: 1.5 minutes on a quiet 2-core machine, 4 at a load of 10; each of its waits is bounded
# by T.
@pytest.mark.timeout(1800)
def test_a_run_across_three_hosts_in_phases(run):
    phase = Phases()
    with phase("1. training proceeds with the actors on B and C"):
        training_proceeds_with_actors_on_b_and_c(run)
    with phase("2. a late actor on C joins and its episodes arrive"):
        late = a_late_actor_on_c_joins_and_its_episodes_arrive(run)
    with phase("2b. the late actor acts with the current weights from its first episode", goes_on=True):
        the_late_actor_acts_with_the_current_weights_from_its_first_episode(late)
    with phase("3. the actors on B and C follow a learner killed and resumed"):
        actors_on_b_and_c_follow_a_learner_killed_and_resumed(run)
    with phase("4. B reconnects by itself after its link is down for 20 s"):
        b_reconnects_by_itself_after_its_link_is_down_for_20_s(run)
    with phase("4b. every episode B collected while cut off arrives", goes_on=True):
        every_episode_b_collected_while_cut_off_arrives(run)
    with phase("5. the learner's stop ends every host cleanly"):
        the_learner_stop_ends_every_host_cleanly(run)
    phase.done()
