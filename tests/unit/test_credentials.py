"""`coop credentials` (coop/credentials_cmd.py), offline: the layout, owner-only modes, each role's file holding its
own password only, the certificates (only the router's for server authentication, with its names), the CA's key kept
apart or discarded, refusal to overwrite, and one-line errors naming the bad flag."""

from __future__ import annotations

import json
import re
import stat
import subprocess
from pathlib import Path

import pytest

from common.trust import DEPLOYED_ROLES, ROLES
from coop.cli import main
from coop.credentials_cmd import CA_PRIVATE
from tests.conftest import require_tool


def _json5(path: Path) -> dict:
    return json.loads("".join(line for line in path.read_text().splitlines(keepends=True) if not line.startswith("//")))


def _passwords(out: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in (out / "router" / "users.txt").read_text().split())


def _cert(path: Path) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", "-text"], capture_output=True, text=True,
                          check=True).stdout


def test_one_owner_only_directory_per_role_each_with_its_own_password_only(tmp_path):
    out = tmp_path / "creds"
    assert main(["credentials", "--run-id", "push1", "--out", str(out), "--router-host", "10.0.0.5"]) == 0
    assert {p.name for p in out.iterdir()} == {*DEPLOYED_ROLES, "README.txt"}
    for p in [out, *out.rglob("*")]:
        assert stat.S_IMODE(p.stat().st_mode) == (0o700 if p.is_dir() else 0o600), p
    pw = _passwords(out)
    assert set(pw) == set(ROLES)  # the users file: the roles that connect to the router
    for role in DEPLOYED_ROLES:
        files = {p.name for p in (out / role).iterdir()}
        assert files == ({"router.json5", "users.txt"} if role == "router" else {f"{role}.json5"})
        text = (out / role / f"{role}.json5").read_text()
        assert [r for r, p in pw.items() if p in text] == ([] if role == "router" else [role])  # its own only
    router = _json5(out / "router" / "router.json5")
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert router["transport"]["auth"]["usrpwd"] == {"dictionary_file": f"{out}/router/users.txt"}
    acl = router["access_control"]
    assert acl["default_permission"] == "deny" and all(k.startswith(("coop/push1/", "coop/*/")) for r in acl["rules"]
                                                       for k in r["key_exprs"])
    actor = _json5(out / "actor" / "actor.json5")
    assert actor["mode"] == "client" and actor["connect"]["endpoints"] == ["tcp/10.0.0.5:7447"]
    assert actor["transport"]["auth"]["usrpwd"] == {"user": "actor", "password": pw["actor"]}
    assert "link" not in actor["transport"]


def test_tls_gives_each_role_the_ca_and_its_own_key_pair_only_the_routers_for_servers(tmp_path):
    require_tool("openssl", "COOP_REQUIRE_OPENSSL", "coop credentials --tls makes the CA with it")
    out = tmp_path / "creds"
    assert main(["credentials", "--run-id", "r1", "--out", str(out), "--tls", "--router-host", "router",
                 "--router-host", "10.0.0.5", "--mount", "/run/secrets/coop-rl", "--keep-ca-key"]) == 0
    for p in [out, *out.rglob("*")]:
        assert stat.S_IMODE(p.stat().st_mode) == (0o700 if p.is_dir() else 0o600), p
    ca_key = (out / CA_PRIVATE / "ca.key").read_text()
    keys = {}
    for role in DEPLOYED_ROLES:
        d = out / role
        own = {f"{role}.json5", "ca.crt", f"{role}.crt", f"{role}.key"} | ({"users.txt"} if role == "router" else set())
        assert {p.name for p in d.iterdir()} == own, role
        keys[role] = (d / f"{role}.key").read_text()
        assert "PRIVATE KEY" in keys[role] and ca_key not in [p.read_text() for p in d.iterdir()]
        verify = subprocess.run(["openssl", "verify", "-CAfile", str(d / "ca.crt"), str(d / f"{role}.crt")],
                                capture_output=True, text=True)
        assert verify.returncode == 0, verify.stdout + verify.stderr
        text = _cert(d / f"{role}.crt")
        assert re.search(rf"Subject: CN\s?=\s?{role}\n", text), text
        assert "CA:FALSE" in text and "TLS Web Client Authentication" in text
        if role == "router":
            assert "TLS Web Server Authentication" in text and "DNS:router, IP Address:10.0.0.5" in text
        else:
            assert "TLS Web Server Authentication" not in text and "Subject Alternative Name" not in text
        tls = _json5(d / f"{role}.json5")["transport"]["link"]["tls"]
        assert tls["root_ca_certificate"] == (f"{d}/ca.crt" if role == "status" else "/run/secrets/coop-rl/ca.crt")
        assert tls["enable_mtls"] and tls["connect_private_key"].endswith(f"/{role}.key")
        assert ("listen_private_key" in tls) == (role == "router")
    assert len(set(keys.values())) == len(DEPLOYED_ROLES)  # a key pair per role
    assert "CA:TRUE" in _cert(out / CA_PRIVATE / "ca.crt")
    assert _json5(out / "actor" / "actor.json5")["connect"]["endpoints"] == ["tls/router:7447"]
    # without --keep-ca-key the CA's key is gone: nothing under DIR can sign another certificate
    again = tmp_path / "again"
    assert main(["credentials", "--run-id", "r1", "--out", str(again), "--tls"]) == 0
    assert not (again / CA_PRIVATE).exists()
    assert sum("PRIVATE KEY" in p.read_text() for p in again.rglob("*") if p.is_file()) == len(DEPLOYED_ROLES)



@pytest.mark.parametrize("tls", [False, True], ids=["passwords", "tls"])
def test_actors_n_issues_each_actor_its_own_directory_bound_to_its_id(tmp_path, tls):
    if tls:
        require_tool("openssl", "COOP_REQUIRE_OPENSSL", "coop credentials --tls makes the CA with it")
    out = tmp_path / "creds"
    assert main(["credentials", "--run-id", "r1", "--out", str(out), "--actors", "3", *(["--tls"] if tls else [])]) == 0
    users = ["actor-0", "actor-1", "actor-2"]
    assert {p.name for p in out.iterdir()} == {*DEPLOYED_ROLES, *users, "README.txt"}
    pw = _passwords(out)
    assert set(pw) == {*ROLES, *users} and len(set(pw.values())) == len(pw)
    for k, user in enumerate(users):
        d = out / user
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        assert {p.name for p in d.iterdir()} == {f"{user}.json5", *({"ca.crt", f"{user}.crt", f"{user}.key"} if tls else ())}
        text = (d / f"{user}.json5").read_text()
        assert [u for u, p in pw.items() if p in text] == [user]  # its own password only
        assert f"--actor-id {k} --zenoh-config" in text  # the command it runs with, in its comment
        cfg = _json5(d / f"{user}.json5")
        assert cfg["transport"]["auth"]["usrpwd"] == {"user": user, "password": pw[user]}
        if tls:
            assert re.search(rf"Subject: CN\s?=\s?{user}\n", _cert(d / f"{user}.crt"))
            assert cfg["transport"]["link"]["tls"]["connect_certificate"] == f"{d}/{user}.crt"
    acl = _json5(out / "router" / "router.json5")["access_control"]
    assert {s["id"] for s in acl["subjects"]} >= {f"{u}-by-{w}" for u in users for w in ("username", "cert")}
    assert "--actor-id K" in (out / "README.txt").read_text()
    # fewer actors with --force: the directories of the ones no longer issued are gone
    assert main(["credentials", "--run-id", "r1", "--out", str(out), "--actors", "1", "--force"]) == 0
    assert {p.name for p in out.iterdir()} == {*DEPLOYED_ROLES, "actor-0", "README.txt"}


def test_existing_credentials_are_replaced_only_with_force(tmp_path, capsys):
    out = tmp_path / "creds"
    assert main(["credentials", "--run-id", "r1", "--out", str(out)]) == 0
    before = (out / "router" / "users.txt").read_text()
    assert main(["credentials", "--run-id", "r1", "--out", str(out)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("coop credentials: error: --out") and "--force" in line
    assert (out / "router" / "users.txt").read_text() == before
    assert main(["credentials", "--run-id", "r1", "--out", str(out), "--force"]) == 0
    assert (out / "router" / "users.txt").read_text() != before  # new passwords


@pytest.mark.parametrize(("argv", "flag"), [
    ([], "--run-id"),
    (["--run-id", "a/b"], "--run-id"),
    (["--run-id", "r"], "--out"),
    (["--run-id", "r", "--out", "D", "--router-host", "a b"], "--router-host"),
    (["--run-id", "r", "--out", "D", "--listen", "tls/0.0.0.0:7447"], "--listen"),
    (["--run-id", "r", "--out", "D", "--tls", "--connect", "tcp/h:7447"], "--connect"),
    (["--run-id", "r", "--out", "D", "--connect", "h:7447"], "--connect"),
    (["--run-id", "r", "--out", "D", "--mount", "relative/dir"], "--mount"),
    (["--run-id", "r", "--out", "D", "--days", "0"], "--days"),
    (["--run-id", "r", "--out", "D", "--actors", "-1"], "--actors"),
])
def test_bad_flags_are_one_line_errors_naming_the_flag(tmp_path, capsys, argv, flag):
    argv = [str(tmp_path / a) if a == "D" else a for a in argv]
    assert main(["credentials", *argv]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"coop credentials: error: {flag}"), line
    assert not any(tmp_path.iterdir())  # nothing written
