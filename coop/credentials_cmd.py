"""`coop credentials`: the credentials of one deployed run, one directory per role, so that every container, pod or
unit mounts its own role's directory and nothing else.

    coop credentials --run-id push1 --out deploy/credentials --router-host 10.0.0.5
    coop credentials --run-id push1 --out deploy/credentials --tls --router-host router --router-host 10.0.0.5 \\
        --mount /etc/coop-rl/credentials        # where each container sees its role's directory
    coop credentials --run-id push1 --out /etc/coop-rl/credentials --router-host 10.0.0.5 --actors 16

writes, owner-only (directories 0700, files 0600):

    DIR/router/   router.json5 (listen endpoints, the users file, the run's access control), users.txt
    DIR/replay/   replay.json5 (a client of the router with the replay role's password only)
    DIR/learner/  learner.json5
    DIR/actor/    actor.json5
    DIR/status/   status.json5 (for `coop status`, run on this machine)
    DIR/actor-K/  actor-K.json5, K = 0 .. N-1 with `--actors N`: an actor bound to id K
    DIR/README.txt

`--actors N` issues per-actor credentials besides the shared actor role: user (and with --tls certificate common name)
`actor-K` has its own password and may act only as actor K (its episodes, stats, liveliness token and acks: the
router's access control, `common.trust.actor_grants`), so no actor can speak or hear for another. A Zenoh file cannot
say which id a component takes: actor K runs `coop actor --actor-id K --zenoh-config DIR/actor-K/actor-K.json5` (with
another id its puts and its acks are denied at the router). The shared `actor` role stays for actors that derive ids.

With `--tls` each role's directory also holds the run's CA certificate `ca.crt` and the role's own key pair
(`ROLE.crt`, `ROLE.key`: EC P-256, common name = role, which the router's access control matches): only the router's
certificate is valid for server authentication, for the names in `--router-host`; the others are client
certificates. The CA's key signs them and is then discarded (`--keep-ca-key`: DIR/ca-private/, never to be deployed),
so no deployed machine can mint a certificate. Certificates come from the `openssl` command, as in
deploy/make_test_ca.sh. The router's users file holds every role's password: it, and only it, stays on the router.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path

from common.messages import MAX_ACTOR_ID
from common.trust import (
    DEPLOYED_ROLES,
    ROLES,
    actor_users,
    credential_configs,
    new_passwords,
    to_json5,
    users_file_text,
    write_private,
)

HELP = "Make a run's credentials: per-role passwords (with --tls a CA and per-role certificates), a directory per role."

_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_DNS = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_ENDPOINT = re.compile(r"^(tcp|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")
CA_PRIVATE = "ca-private"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("credentials", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-id", metavar="ID", help="The run these credentials are for: the router's access control admits "
                   "this run's keys only ('*': any run). Required.")
    p.add_argument("--out", metavar="DIR", help="Directory to write (DIR/ROLE/ per role). Required.")
    p.add_argument("--tls", action="store_true", help="Mutual TLS too: a CA and a key pair per role (needs openssl).")
    p.add_argument("--router-host", action="append", metavar="NAME",
                   help="A name or address the components reach the router by (repeatable): the router certificate's "
                   "names with --tls, and the first is the default --connect host (default: localhost, 127.0.0.1).")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Where the router listens (repeatable; default: tcp/0.0.0.0:7447, tls/ with --tls).")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Where the other roles reach the router (repeatable; default: PROTO/FIRST_ROUTER_HOST:PORT). "
                   "--listen and --connect on a component's command line win over its file.")
    p.add_argument("--mount", metavar="PATH",
                   help="Where the router, replay server, learner and actors find their role's directory, e.g. a "
                   "container's mount point; '{role}' in PATH is the role's name (default: DIR/{role}, absolute). The "
                   "status role's file keeps this machine's paths.")
    p.add_argument("--actors", type=int, default=0, metavar="N",
                   help="Also issue per-actor credentials actor-0 .. actor-(N-1), DIR/actor-K/ each, bound to actor id "
                   "K by the router's access control (run with --actor-id K). Default: 0, the shared actor role only.")
    p.add_argument("--days", type=int, default=365, help="Validity of the certificates in days (default: 365).")
    p.add_argument("--keep-ca-key", action="store_true",
                   help=f"Keep the CA's key in DIR/{CA_PRIVATE}/ (owner-only; never deploy it). Default: discard it.")
    p.add_argument("--force", action="store_true", help="Replace the credentials DIR already holds.")
    return p


def _endpoint(value: str, flag: str, tls: bool) -> str:
    m = _ENDPOINT.match(value)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"{flag}: {value!r} is not an endpoint like tcp/HOST:PORT or tls/HOST:PORT")
    if (m.group(1) == "tls") != tls:
        raise ValueError(f"{flag}: {value} with{'' if tls else 'out'} --tls: use {'tls' if tls else 'tcp'}/ endpoints")
    return value


def _san(host: str) -> str:
    try:
        return f"IP:{ipaddress.ip_address(host)}"
    except ValueError:
        pass
    if not _DNS.match(host):
        raise ValueError(f"--router-host: {host!r} is neither an IP address nor a DNS name")
    return f"DNS:{host}"


def check_args(args: argparse.Namespace) -> dict:
    """The validated settings, or ValueError naming the bad flag."""
    if not args.run_id:
        raise ValueError("--run-id is required")
    if args.run_id != "*" and not _RUN_ID.match(args.run_id):
        raise ValueError(f"--run-id: {args.run_id!r}: letters, digits, '.', '_' and '-' only (or '*' for any run)")
    if not args.out:
        raise ValueError("--out is required")
    if not 0 <= args.actors <= MAX_ACTOR_ID + 1:
        raise ValueError(f"--actors: {args.actors}: between 0 and {MAX_ACTOR_ID + 1}")
    if args.days < 1:
        raise ValueError(f"--days: {args.days}: at least 1")
    hosts = list(args.router_host or ["localhost", "127.0.0.1"])
    sans = [_san(h) for h in hosts]
    proto = "tls" if args.tls else "tcp"
    listen = [_endpoint(e, "--listen", args.tls) for e in (args.listen or [f"{proto}/0.0.0.0:7447"])]
    port = listen[0].rsplit(":", 1)[1]
    first = f"[{hosts[0]}]" if ":" in hosts[0] else hosts[0]
    connect = [_endpoint(e, "--connect", args.tls) for e in (args.connect or [f"{proto}/{first}:{port}"])]
    out = Path(args.out).resolve()
    mount = args.mount or str(out / "{role}")
    if not mount.startswith("/"):
        raise ValueError(f"--mount: {mount!r} is not absolute (Zenoh reads relative paths from each component's "
                         "working directory)")
    if args.tls and shutil.which("openssl") is None:
        raise RuntimeError("--tls needs the openssl command (e.g. apt-get install openssl)")
    return {"run_id": args.run_id, "out": out, "hosts": hosts, "sans": sans, "listen": listen, "connect": connect,
            "mount": mount, "tls": args.tls, "days": args.days, "actors": args.actors}


def _openssl(*argv: str, cwd: Path) -> None:
    proc = subprocess.run(["openssl", *argv], cwd=cwd, capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise RuntimeError(f"openssl {argv[0]} failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}")


def make_certificates(work: Path, run_id: str, roles: tuple[str, ...], router_sans: list[str], days: int) -> None:
    """In `work`: ca.crt and ca.key, and per role ROLE.crt + ROLE.key signed by that CA (EC P-256, common name =
    role; the router's for server and client authentication with subjectAltName `router_sans`, the others' for
    client authentication only)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-days", str(days), "-subj", f"/CN=coop-rl CA of run {run_id}", "-keyout", "ca.key",
             "-out", "ca.crt", "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=work)
    for role in roles:
        _openssl("req", *ec, "-subj", f"/CN={role}", "-keyout", f"{role}.key", "-out", f"{role}.csr", cwd=work)
        ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature",
               "subjectKeyIdentifier=hash", "authorityKeyIdentifier=keyid"]
        if role == "router":
            ext += ["extendedKeyUsage=serverAuth,clientAuth", "subjectAltName=" + ",".join(router_sans)]
        else:
            ext += ["extendedKeyUsage=clientAuth"]
        (work / f"{role}.ext").write_text("\n".join(ext) + "\n")
        _openssl("x509", "-req", "-in", f"{role}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-set_serial",
                 str(secrets.randbits(63)), "-days", str(days), "-sha256", "-extfile", f"{role}.ext",
                 "-out", f"{role}.crt", cwd=work)


def _readme(s: dict) -> str:
    tls = " + ca.crt, ROLE.crt, ROLE.key" if s["tls"] else ""
    return (
        f"coop credentials for run {s['run_id']} (generated by `coop credentials`; owner-only).\n\n"
        f"Each directory ROLE/ holds ROLE.json5{tls}: mount or copy exactly one role's directory\n"
        f"to each component, where its file expects it ({s['mount']}), and give it\n"
        f"`--zenoh-config {s['mount'].replace('{role}', 'ROLE')}/ROLE.json5` (status: this machine's status/status.json5).\n"
        + ("actor-K/ (K = 0, 1, ...) is actor K's own: run it as `coop actor --actor-id K` (its other ids are denied).\n"
           if s.get("actors") else "")
        + "router/users.txt holds every role's password: it belongs on the router only.\n"
        + (f"{CA_PRIVATE}/ holds the CA's key: NEVER deploy it (anyone with it can mint any role's certificate).\n"
           if (s["out"] / CA_PRIVATE).exists() else "")
    )


def write_credentials(s: dict, force: bool = False, keep_ca_key: bool = False) -> dict[str, Path]:
    """Write the run's credentials into s["out"] (see the module's docstring); the directory of each role."""
    out: Path = s["out"]
    names = (*DEPLOYED_ROLES, *actor_users(s.get("actors", 0)))  # a directory each
    ours = [out / r for r in (*DEPLOYED_ROLES, CA_PRIVATE)] + sorted(out.glob("actor-*")) + [out / "README.txt"]
    existing = [p.name for p in ours if p.exists()]
    if existing and not force:
        raise FileExistsError(f"--out {out} already holds credentials ({', '.join(existing)}): pass --force to replace them")
    for p in ours:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    dirs = {}
    for role in names:
        dirs[role] = out / role
        dirs[role].mkdir(mode=0o700)
        dirs[role].chmod(0o700)
    mounted = {r: str(dirs[r]) if r == "status" else s["mount"].replace("{role}", r) for r in names}
    pw = new_passwords((*ROLES, *names[len(DEPLOYED_ROLES):]))
    cfgs = credential_configs(s["run_id"], pw, s["listen"], s["connect"], mounted, tls=s["tls"],
                              actors=s.get("actors", 0))
    for role, cfg in cfgs.items():
        if role == "router":
            use = f"coop router --zenoh-config {mounted[role]}/router.json5"
        elif role.startswith("actor-"):
            use = (f"coop actor --run-id {s['run_id']} --actor-id {role.removeprefix('actor-')} "
                   f"--zenoh-config {mounted[role]}/{role}.json5")
        else:
            use = f"coop {role} --run-id {s['run_id']} --zenoh-config {mounted[role]}/{role}.json5"
        note = (f"coop credentials: the {role} role of run {s['run_id']} (owner-only; mount this directory on the "
                f"{role} only):\n  {use}")
        write_private(dirs[role] / f"{role}.json5", to_json5(cfg, note))
    write_private(dirs["router"] / "users.txt", users_file_text(pw))
    if s["tls"]:
        with tempfile.TemporaryDirectory(prefix="coop-ca-") as tmp:
            work = Path(tmp)
            make_certificates(work, s["run_id"], names, s["sans"], s["days"])
            ca = (work / "ca.crt").read_text()
            for role in names:
                write_private(dirs[role] / "ca.crt", ca)
                for suffix in ("crt", "key"):
                    write_private(dirs[role] / f"{role}.{suffix}", (work / f"{role}.{suffix}").read_text())
            if keep_ca_key:
                private = out / CA_PRIVATE
                private.mkdir(mode=0o700)
                write_private(private / "ca.key", (work / "ca.key").read_text())
                write_private(private / "ca.crt", ca)
                write_private(private / "NEVER-DEPLOY.txt", "The CA's key of these credentials: keep it on this "
                              "machine only. Anyone who holds it can make a certificate for any role.\n")
    write_private(out / "README.txt", _readme(s))
    return dirs


def run(args: argparse.Namespace) -> int:
    try:
        s = check_args(args)
        dirs = write_credentials(s, force=args.force, keep_ca_key=args.keep_ca_key)
    except FileExistsError as e:
        raise ValueError(str(e)) from None
    kind = "passwords and mutual TLS (a CA and a key pair per role)" if s["tls"] else "passwords"
    print(f"coop credentials: run {s['run_id']}, {kind}, router at {', '.join(s['listen'])}, clients connect to "
          f"{', '.join(s['connect'])}")
    for d in dirs.values():
        print(f"  {d}/: {', '.join(sorted(p.name for p in d.iterdir()))}")
    print(f"Mount each role's directory on that role only (at {s['mount']}); router/users.txt stays on the router.")
    return 0
