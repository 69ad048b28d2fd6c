"""The trust configuration: deploy files in step with their generator, private files, the Zenoh config merge."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from common.config import ZenohConfig
from common.transport import zenoh_config
from common.trust import ROLES, access_control, actor_users, deploy_files, write_private

REPO = Path(__file__).resolve().parents[2]


def test_deploy_zenoh_files_are_the_generators_output():
    for name, text in deploy_files().items():
        path = REPO / "deploy" / "zenoh" / name
        assert path.read_text() == text, f"{path} is stale: regenerate it (common.trust.deploy_files says how)"


def test_access_control_allows_each_role_its_grants_only():
    acl = access_control("r1")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    by_subject = {s: p["rules"] for p in acl["policies"] for s in p["subjects"]}
    rules = {r["id"]: r for r in acl["rules"]}

    def allowed(role: str, flow: str, message: str) -> set[str]:
        return {k for rid in by_subject[f"{role}-by-username"] for k in rules[rid]["key_exprs"]
                if rules[rid]["flows"] == [flow] and message in rules[rid]["messages"]}

    assert allowed("actor", "ingress", "put") == {"coop/r1/episodes/*", "coop/r1/stats/actor/*"}
    assert allowed("learner", "ingress", "put") == {"coop/r1/weights", "coop/r1/control", "coop/r1/stats/learner/0"}
    assert allowed("learner", "ingress", "query") == {"coop/r1/sample"}
    assert allowed("actor", "ingress", "query") == {"coop/r1/weights/latest"}  # the newest weights, nothing else
    assert allowed("status", "ingress", "put") == set() and allowed("status", "ingress", "query") == set()
    assert allowed("replay", "ingress", "query") == set()
    assert allowed("replay", "ingress", "reply") == {"coop/r1/sample"}
    # only the learner answers weights/latest, and only it may declare that queryable
    assert allowed("learner", "ingress", "reply") == {"coop/r1/weights/latest"}
    assert allowed("learner", "ingress", "declare_queryable") == {"coop/r1/weights/latest"}
    for role in ("actor", "replay", "status"):
        assert "coop/r1/weights/latest" not in allowed(role, "ingress", "reply") | allowed(role, "ingress", "declare_queryable")
    assert allowed("actor", "egress", "reply") >= {"coop/r1/weights/latest"}
    # actors hear the learner's and each other's liveliness (start-up wait; derived ids skip the live ones)
    assert allowed("actor", "ingress", "liveliness_query") == {
        "coop/r1/alive/replay/0", "coop/r1/alive/learner/0", "coop/r1/alive/actor/*", "coop/r1/claim/actor/*/*"}
    # derived ids are claimed (actors.identity): actors declare and query claims and hear each other's; nobody else
    assert allowed("actor", "ingress", "liveliness_token") == {"coop/r1/alive/actor/*", "coop/r1/claim/actor/*/*"}
    assert "coop/r1/claim/actor/*/*" in allowed("actor", "egress", "liveliness_token") & allowed("actor", "egress", "reply")
    for role in ("learner", "replay", "status"):
        for flow in ("ingress", "egress"):
            assert not any("claim" in k for m in ("liveliness_token", "liveliness_query", "reply")
                           for k in allowed(role, flow, m))
    # the replay server follows the learner's version in its weights broadcasts, and may not publish any
    assert "coop/r1/weights" in allowed("replay", "ingress", "declare_subscriber")
    assert "coop/r1/weights" in allowed("replay", "egress", "put")
    assert allowed("replay", "ingress", "put") == {"coop/r1/stats/replay/0", "coop/r1/ack/*"}
    # acks: only the replay server puts them (actors, the learner and status views may not), actors hear them
    for role in ("actor", "learner", "status"):
        assert not any(k.startswith("coop/r1/ack") for k in allowed(role, "ingress", "put"))
    assert "coop/r1/ack/*" in allowed("actor", "ingress", "declare_subscriber")
    assert "coop/r1/ack/*" in allowed("actor", "egress", "put")
    assert "coop/r1/ack/*" in allowed("replay", "egress", "declare_subscriber")  # its puts find the subscribers
    assert {s["id"] for s in acl["subjects"]} == {f"{r}-by-{k}" for r in ROLES for k in ("username", "cert")}


def test_per_actor_users_get_the_actor_roles_grants_for_their_own_id_only():
    acl = access_control("r1", actors=3)
    assert actor_users(3) == ["actor-0", "actor-1", "actor-2"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert len(rules) == len(acl["rules"])  # rule ids unique
    by_subject = {s: p["rules"] for p in acl["policies"] for s in p["subjects"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["actor-1-by-username"] == {"id": "actor-1-by-username", "usernames": ["actor-1"]}
    assert subjects["actor-1-by-cert"] == {"id": "actor-1-by-cert", "cert_common_names": ["actor-1"]}

    def grants(subject: str) -> set[tuple[str, str, str]]:
        return {(f, m, k) for rid in by_subject[subject] for f in rules[rid]["flows"] for m in rules[rid]["messages"]
                for k in rules[rid]["key_exprs"]}

    shared = grants("actor-by-username")
    for k in range(3):
        own = grants(f"actor-{k}-by-username")
        assert own == grants(f"actor-{k}-by-cert")
        # the shared role's grants, each actor's own keys for id K in place of '*', and no claims
        expected = {(f, m, key.replace("claim/actor/*/*", "").replace("/*", f"/{k}")
                     if (f, m) in {("ingress", "put"), ("ingress", "liveliness_token"), ("egress", "put")}
                     or (f, m, key) == ("ingress", "declare_subscriber", "coop/r1/ack/*") else key)
                    for f, m, key in shared if "claim" not in key}
        assert own == expected, own ^ expected
        put = {key for f, m, key in own if (f, m) == ("ingress", "put")}
        assert put == {f"coop/r1/episodes/{k}", f"coop/r1/stats/actor/{k}"}
        assert {key for f, m, key in own if (f, m) == ("ingress", "liveliness_token")} == {f"coop/r1/alive/actor/{k}"}
        assert f"coop/r1/ack/{k}" in {key for f, m, key in own if (f, m) == ("ingress", "declare_subscriber")}
        assert not any("ack/*" in key for f, m, key in own)
        # what an actor only hears of stays the role's: the replay server's subscription to every actor's episodes
        assert ("egress", "declare_subscriber", "coop/r1/episodes/*") in own
    base = access_control("r1")["rules"]
    assert acl["rules"][:len(base)] == base  # the roles' rules as without per-actor users


def test_private_files_are_owner_only(tmp_path):
    p = tmp_path / "secret.json5"
    p.write_text("old")
    p.chmod(0o644)
    write_private(p, "new")
    assert p.read_text() == "new" and stat.S_IMODE(p.stat().st_mode) == 0o600


def test_zenoh_file_is_merged_under_the_flags(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('// a comment\n{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] }, '
                 'transport: { auth: { usrpwd: { user: "actor", password: "pw" } } } }\n')
    conf = zenoh_config(ZenohConfig(zenoh_config=str(f)))  # flags at their defaults: the file's settings stay
    get = lambda k: json.loads(conf.get_json(k))  # noqa: E731
    assert get("mode") == "client" and get("connect/endpoints") == ["tcp/127.0.0.1:9"]
    assert get("transport/auth/usrpwd/user") == "actor"
    assert get("scouting/multicast/enabled") is False  # not in the file: our default
    assert get("connect/timeout_ms") > 0  # a client gives up in bounded time
    conf = zenoh_config(ZenohConfig(zenoh_config=str(f), mode="router", connect=["tcp/127.0.0.1:5"]))
    assert json.loads(conf.get_json("mode")) == "router"  # flags given win
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:5"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == "pw"


def test_a_bad_zenoh_file_names_itself(tmp_path):
    f = tmp_path / "bad.json5"
    f.write_text("{ modez: 1 }")
    with pytest.raises(ValueError, match="bad.json5"):
        zenoh_config(ZenohConfig(zenoh_config=str(f)))


def test_open_run_writes_no_credentials(tmp_path):
    """--open-run opts out: no zenoh.json5, no per-run credentials (a user's --zenoh-config still applies)."""
    from coop.launcher import write_zenoh_files

    files = write_zenoh_files(tmp_path, "r1", "tcp/127.0.0.1:7447", "", open_run=True)
    assert files == {"hub": "", "learner": "", "actor": ""}
    assert not (tmp_path / "zenoh.json5").exists() and not (tmp_path / "zenoh").exists()
    files = write_zenoh_files(tmp_path / "secured", "r1", "tcp/127.0.0.1:7447", "", open_run=False)
    assert set(files) == {"hub", "learner", "actor"} and (tmp_path / "secured" / "zenoh.json5").exists()
