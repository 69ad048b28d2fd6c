"""Who may do what on a run's keys: Zenoh configuration for authentication and access control, by role.

Zenoh's own mechanisms do the work: user/password authentication (`transport/auth/usrpwd`), TLS with mutual
authentication (`transport/link/tls`, `tls/` endpoints) and access control (`access_control`: rules by key
expression and message kind, subjects by username or certificate common name). This module only writes their
configuration: the access-control section for a run (`access_control`), the per-run credentials `coop train`
generates (`new_passwords`, `users_file_text`) and the JSON5 configurations of the hub and of each role
(`hub_config`, `role_config`). `deploy/zenoh/*.json5` are this module's output for any run (`coop/*`), with TLS.

Where access control is enforced: at the hub (a Zenoh router, or the replay server running as one), which accepts
every component's connection. User/password authentication identifies the *connecting* side to the accepting one only
(checked on zenoh 1.10.2: an access-control rule on the connecting side never matches the acceptor's username), so
the rules live on the accepting router, and every component is a client of it, talking through it only (no direct
peer-to-peer links that would bypass it). With mutual TLS both sides know each other's common name.

Roles and what each may do (everything else is denied):

| role    | puts                                   | subscribes to / queries                                 |
| ------- | -------------------------------------- | ------------------------------------------------------- |
| actor   | episodes, its stats, its liveliness, its id claims (claim/actor/<id>/<claimant>) | weights, control, replay stats, acks; the newest weights (query weights/latest); replay, learner and actor liveliness; actors' id claims (query) |
| learner | weights, control, its stats, liveliness; weights/latest replies (the only role that may answer it) | sample (the only role that may query it), actors' liveliness |
| replay  | its stats, its liveliness, acks (the only role that may put them); sample replies | episodes, control, learner stats, weights (version); actors' liveliness |
| status  | nothing                                | every stats and liveliness key of the run               |
| actor-K | the actor's, for id K only: episodes/K, stats/actor/K, liveliness alive/actor/K (no claims) | the actor's, but of the acks only ack/K |

`actor-K` (K = 0, 1, ...: `actor_users`, issued by `coop credentials --actors N`) binds an actor's credentials to its
id, so that no actor can put episodes, stats or a liveliness token under another's id, nor hear another's acks; the
shared `actor` role stays for runs whose actors derive their ids (any id, hence claims).
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any

ROLES = ("replay", "learner", "actor", "status")
DEPLOYED_ROLES = ("router", *ROLES)  # the roles `coop credentials` makes a directory for (the router is the hub)

# (flow, message kinds, key expressions under coop/<run>) allowed to each role, as seen by the hub.
_LIVE = ["declare_liveliness_subscriber", "liveliness_query"]


def actor_grants(me: str = "*") -> list[tuple[str, list[str], list[str]]]:
    """The actor role's grants. `me`: the id its credentials are bound to ('*': the shared `actor` role, any id, which
    derives its own with claims). An actor of its own id puts, declares and hears its own keys only (episodes, stats,
    liveliness, acks), and needs no claims; what it only listens to (weights, control, the others' liveliness and the
    replay server's subscription to every actor's episodes, which its publisher must hear of) is the role's."""
    claims = ["claim/actor/*/*"] if me == "*" else []
    return [
        ("ingress", ["put"], [f"episodes/{me}", f"stats/actor/{me}"]),
        ("ingress", ["liveliness_token"], [f"alive/actor/{me}", *claims]),
        ("ingress", ["declare_subscriber"], ["weights", "control", "stats/replay/0", f"ack/{me}"]),
        ("ingress", ["query"], ["weights/latest"]),
        ("ingress", _LIVE, ["alive/replay/0", "alive/learner/0", "alive/actor/*"]),
        *([("ingress", ["liveliness_query"], claims)] if claims else []),
        ("egress", ["put"], ["weights", "control", "stats/replay/0", f"ack/{me}"]),
        ("egress", ["reply"], ["weights/latest"]),
        ("egress", ["liveliness_token", "reply"], ["alive/replay/0", "alive/learner/0", "alive/actor/*", *claims]),
        ("egress", ["declare_subscriber"], ["episodes/*", "stats/actor/*", "stats/**"]),
        ("egress", ["declare_queryable"], ["weights/latest"]),
    ]


_GRANTS: dict[str, list[tuple[str, list[str], list[str]]]] = {
    "actor": actor_grants(),
    "learner": [
        ("ingress", ["put"], ["weights", "control", "stats/learner/0"]),
        ("ingress", ["query"], ["sample"]),
        ("ingress", ["declare_queryable"], ["weights/latest"]),
        ("ingress", ["reply"], ["weights/latest"]),
        ("ingress", ["liveliness_token"], ["alive/learner/0"]),
        ("ingress", _LIVE, ["alive/actor/*", "alive/learner/0", "alive/replay/0"]),
        ("egress", ["reply"], ["sample"]),
        ("egress", ["query"], ["weights/latest"]),
        ("egress", ["liveliness_token", "reply"], ["alive/actor/*", "alive/learner/0", "alive/replay/0"]),
        ("egress", ["declare_subscriber"], ["weights", "control", "stats/learner/0", "stats/**"]),
        ("egress", ["declare_queryable"], ["sample"]),
    ],
    "replay": [
        ("ingress", ["declare_subscriber"], ["episodes/*", "control", "stats/learner/0", "weights"]),
        ("ingress", ["declare_queryable"], ["sample"]),
        ("ingress", ["reply"], ["sample"]),
        ("ingress", ["put"], ["stats/replay/0", "ack/*"]),
        ("ingress", ["liveliness_token"], ["alive/replay/0"]),
        ("ingress", _LIVE, ["alive/replay/0", "alive/actor/*"]),
        ("egress", ["put"], ["episodes/*", "control", "stats/learner/0", "weights"]),
        ("egress", ["query"], ["sample"]),
        ("egress", ["liveliness_token", "reply"], ["alive/replay/0", "alive/actor/*"]),
        ("egress", ["declare_subscriber"], ["stats/replay/0", "stats/**", "ack/*"]),
    ],
    "status": [
        ("ingress", ["declare_subscriber"], ["stats/**"]),
        ("ingress", _LIVE, ["alive/*/*"]),
        ("egress", ["put"], ["stats/**"]),
        ("egress", ["liveliness_token", "reply"], ["alive/*/*"]),
    ],
}
# A status view that does not know the run id listens on every run's keys; the hub still sends it only this run's.
# Publishers must hear of the subscriptions that want their data (a client's publisher drops what nobody it knows of
# subscribes to): hence the declare_subscriber egress grants of the stats keys status views subscribe to.
_STATS_VIEWS = [("egress", ["declare_subscriber"], ["coop/*/stats/**"])]
_ANY_RUN = {
    "status": [("ingress", ["declare_subscriber"], ["coop/*/stats/**"]), ("ingress", _LIVE, ["coop/*/alive/*/*"])],
    "actor": _STATS_VIEWS,
    "learner": _STATS_VIEWS,
    "replay": _STATS_VIEWS,
}


def actor_users(actors: int) -> list[str]:
    """The users (and certificate common names) of per-actor credentials: actor-0 .. actor-(actors-1), each bound to
    its own id (`actor_grants`)."""
    return [f"actor-{k}" for k in range(actors)]


def access_control(run_id: str = "*", actors: int = 0) -> dict[str, Any]:
    """Zenoh's `access_control` section for the hub of run `run_id` ('*': any run): deny by default, allow each role
    (username or certificate common name equal to the role's name) exactly its grants, and each of the first `actors`
    per-actor users (`actor_users`) the actor role's grants for its own id only."""
    prefix = f"coop/{run_id}"
    holders = [(role, role, _GRANTS[role]) for role in ROLES]
    holders += [(user, "actor", actor_grants(str(k))) for k, user in enumerate(actor_users(actors))]
    rules, subjects, policies = [], [], []
    for name, role, role_grants in holders:
        ids = []
        grants = [(f, m, [f"{prefix}/{k}" for k in keys]) for f, m, keys in role_grants]
        if run_id != "*":
            grants += _ANY_RUN.get(role, [])
        for i, (flow, messages, keys) in enumerate(grants):
            rid = f"{name}-{flow}-{i}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys})
            ids.append(rid)
        # Two subjects per holder: by user/password name, or by TLS certificate common name (lists in one subject AND).
        subjects += [{"id": f"{name}-by-username", "usernames": [name]}, {"id": f"{name}-by-cert", "cert_common_names": [name]}]
        policies.append({"rules": ids, "subjects": [f"{name}-by-username", f"{name}-by-cert"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def new_passwords(roles: tuple[str, ...] = ROLES) -> dict[str, str]:
    """A fresh random password per role (per run)."""
    return {role: secrets.token_urlsafe(24) for role in roles}


def users_file_text(passwords: dict[str, str]) -> str:
    """Zenoh's usrpwd dictionary file: one 'user:password' per line."""
    return "".join(f"{user}:{pw}\n" for user, pw in passwords.items())


def hub_config(listen: list[str], users_file: str, role: str, password: str, run_id: str = "*") -> dict[str, Any]:
    """The hub's configuration: where it listens, whom it admits (the users file), the run's access control."""
    return {
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": role, "password": password, "dictionary_file": users_file}}},
        "access_control": access_control(run_id),
    }


def role_config(role: str, password: str | None, connect: list[str]) -> dict[str, Any]:
    """A component's configuration: a client of the hub at `connect`, with its role's credentials (none: open)."""
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
    }
    if password is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": role, "password": password}}}
    return cfg


def write_private(path: Path, text: str) -> None:
    """Write `text` to `path` readable and writable by its owner only (mode 0600, also when it already existed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def to_json5(cfg: dict[str, Any], comment: str = "") -> str:
    """A configuration as a JSON5 file (plain JSON is JSON5), with a leading comment."""
    head = "".join(f"// {line}\n" for line in comment.splitlines()) if comment else ""
    return head + json.dumps(cfg, indent=2) + "\n"


def tls_link(cert_dir: str, role: str) -> dict[str, Any]:
    """Zenoh's `transport/link/tls` for `role`: the CA that signs every certificate of the deployment, the role's
    certificate and key (for both accepting and connecting), mutual authentication, host names verified."""
    ca, cert, key = f"{cert_dir}/ca.pem", f"{cert_dir}/{role}.pem", f"{cert_dir}/{role}-key.pem"
    return {
        "root_ca_certificate": ca,
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def deploy_configs(cert_dir: str = "deploy/certs", router: str = "localhost:7447") -> dict[str, dict[str, Any]]:
    """deploy/zenoh/*.json5: a router that enforces the access control of every run (`coop/*`) over mutual TLS, and
    one client configuration per role. Certificates from `deploy/make_test_ca.sh` (common name = role)."""
    out: dict[str, dict[str, Any]] = {
        "router": {
            "mode": "router",
            "listen": {"endpoints": [f"tls/0.0.0.0:{router.rsplit(':', 1)[1]}"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls_link(cert_dir, "router")}},
            "access_control": access_control("*"),
        }
    }
    for role in ROLES:
        cfg = role_config(role, None, [f"tls/{router}"])
        cfg["transport"] = {"link": {"tls": tls_link(cert_dir, role)}}
        out[role] = cfg
    return out


def deploy_files(cert_dir: str = "deploy/certs", router: str = "localhost:7447") -> dict[str, str]:
    """The text of each deploy/zenoh/*.json5 (`deploy_configs` with a comment saying how to use it). Regenerate with
    ``python -c "from common.trust import write_deploy_files; write_deploy_files('deploy/zenoh')"``."""
    out = {}
    for name, cfg in deploy_configs(cert_dir, router).items():
        if name == "router":
            note = (
                "The hub of a multi-machine run: `coop router --zenoh-config deploy/zenoh/router.json5`.\n"
                "Mutual TLS (certificates: deploy/make_test_ca.sh deploy/certs); access control for every run (coop/*)\n"
                "by certificate common name = role; everything else is denied. Generated by common.trust.deploy_files()."
            )
        else:
            note = (
                f"The {name} role: `coop {name} --zenoh-config deploy/zenoh/{name}.json5 --connect tls/ROUTER_HOST:7447`.\n"
                "A client of the router (all its traffic goes through the router, which enforces the access control),\n"
                f"authenticated by its certificate (common name '{name}'). Generated by common.trust.deploy_files()."
            )
        out[f"{name}.json5"] = to_json5(cfg, note)
    return out


def write_deploy_files(out_dir: str) -> None:
    for name, text in deploy_files().items():
        (Path(out_dir) / name).write_text(text)


def tls_files(role_dir: str, role: str) -> tuple[str, str, str]:
    """(CA certificate, certificate, private key) of `role` in its directory as `coop credentials` writes it."""
    return f"{role_dir}/ca.crt", f"{role_dir}/{role}.crt", f"{role_dir}/{role}.key"


def credential_configs(run_id: str, passwords: dict[str, str], listen: list[str], connect: list[str],
                       role_dirs: dict[str, str], tls: bool = False, actors: int = 0) -> dict[str, dict[str, Any]]:
    """The Zenoh configuration of each deployed role (`DEPLOYED_ROLES`) of run `run_id` ('*': any run), as `coop
    credentials` writes them: the router listens at `listen`, admits the users of its users file
    (`role_dirs["router"]/users.txt`, one per role of `ROLES` and per actor user) and enforces the run's access
    control; every other role is its client at `connect` with its own password only, and so is each of the first
    `actors` per-actor users (`actor_users`: `passwords` and `role_dirs` hold theirs too), bound to its own id. With
    `tls`, mutual TLS as well: each role presents its own certificate (common name = role, or actor user) and trusts
    the run's CA only; `role_dirs[role]` is where that role's process finds its files (`tls_files`)."""
    rdir = role_dirs["router"]
    router: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        # The router only accepts: it needs the users file, no user/password of its own.
        "transport": {"auth": {"usrpwd": {"dictionary_file": f"{rdir}/users.txt"}}},
        "access_control": access_control(run_id, actors),
    }
    out = {"router": router}
    clients = [*ROLES, *actor_users(actors)]
    for role in clients:
        out[role] = role_config(role, passwords[role], connect)
    if tls:
        ca, cert, key = tls_files(rdir, "router")
        router["transport"]["link"] = {"tls": {
            "root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key, "enable_mtls": True, "verify_name_on_connect": True,
        }}
        for role in clients:
            ca, cert, key = tls_files(role_dirs[role], role)
            out[role]["transport"]["link"] = {"tls": {
                "root_ca_certificate": ca, "connect_certificate": cert, "connect_private_key": key,
                "enable_mtls": True, "verify_name_on_connect": True,
            }}
    return out
