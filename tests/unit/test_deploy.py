"""The launchers in deploy/ (Docker, Compose, Kubernetes, SLURM, systemd), checked offline: they parse, have the parts
a launch needs, install what the README installs, and every `coop SUBCOMMAND --flag` they contain is a flag of that
subcommand (a typo in a manifest would otherwise surface only on a cluster). What needs a docker daemon, a cluster or
a scheduler is not exercised here; `kubectl kustomize` and `systemd-analyze verify` run where they are installed."""

from __future__ import annotations

import argparse
import configparser
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from common.compat import tomllib
from common.config import load_toml, resolve
from coop.cli import COMPONENT_SECTIONS, build_parser
from tests.conftest import require_tool

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
IMAGE_ROOT = "/opt/coop-rl"  # the repository's place in the images (WORKDIR) and in the systemd units
SHELL_SCRIPTS = sorted([*DEPLOY.glob("*.sh"), *DEPLOY.glob("slurm/*.sh"), *DEPLOY.glob("slurm/*.sbatch")])
DOCKERFILES = [DEPLOY / "docker" / "Dockerfile", DEPLOY / "docker" / "Dockerfile.cuda"]
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
ROLES = ("router", "replay", "learner", "actor")


# ---------------------------------------------------------------------------------------------- command lines


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


SUBPARSERS = _subparsers()
# Scripts that run a coop subcommand: name -> (subcommand, how their leading positionals map onto flags).
WRAPPERS = {"learner.sh": ("learner", ["--run-dir"]), "launch_actors.sh": ("actor", [None])}
_SUB = "|".join(sorted(map(re.escape, SUBPARSERS), key=len, reverse=True))
_CMD_RE = re.compile(rf"(?<![\w./-])(?:coop\s+(?:{_SUB})(?![\w:-])|(?:[\w./-]*/)?(?:learner|launch_actors)\.sh\s)")
_EXPANSIONS = [re.compile(p) for p in (r"\$\(\([^)]*\)\)", r"\$\([^()]*\)", r"\$\{[^}]*\}", r"\$[A-Za-z_][A-Za-z0-9_]*|\$[@*#?0-9]")]


def expand_placeholders(text: str) -> str:
    """Shell and Kubernetes expansions ($VAR, ${VAR...}, $(cmd), $((...)), $(VAR)) as one placeholder word each."""
    for rx in _EXPANSIONS:
        text = rx.sub("VALUE", text)
    return text


def _tokens(text: str) -> list[str]:
    lex = shlex.shlex(text, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    lex.commenters = "#"
    try:
        words = list(lex)
    except ValueError:  # an unbalanced quote in prose
        words = text.split()
    out = []
    for w in words:
        if w and set(w) <= set("();<>|&"):
            break  # the end of this command: &, &&, |, ;, ...
        out.append(w)
    return out


def as_coop_argv(words: list[str]) -> list[str] | None:
    """["coop", SUBCOMMAND, ...] for a coop command line or a wrapper script's (learner.sh RUN_DIR ... ->
    coop learner --run-dir RUN_DIR ...); None for anything else."""
    if not words:
        return None
    name = os.path.basename(words[0])
    if name == "coop" and len(words) > 1:
        return list(words)
    if name in WRAPPERS:
        sub, positionals = WRAPPERS[name]
        rest, out = list(words[1:]), ["coop", sub]
        for flag in positionals:
            if not rest:
                break
            value = rest.pop(0)
            out += [flag, value] if flag else []
        return out + rest
    return None


def commands_in_text(text: str, prose: bool = False) -> list[tuple[list[str], bool]]:
    """Every coop command line in shell-like text (scripts, comments, code), as (argv, complete): continuation lines
    joined, each command from `coop SUBCOMMAND` (or a wrapper script) to the end of its line or shell operator.
    `complete` is False for commands in comments or prose, which may end on a flag whose value the text names."""
    text = text.replace("\\\n", " ")
    found = []
    for line in text.splitlines():
        for m in _CMD_RE.finditer(line):
            argv = as_coop_argv(_tokens(expand_placeholders(line[m.start() :].split("`")[0])))
            if argv:
                found.append((argv, not prose and "#" not in line[: m.start()]))
    return found


def commands_in_markdown(text: str) -> list[tuple[list[str], bool]]:
    """The coop command lines of a Markdown file: in its fenced code blocks and its inline code spans (prose)."""
    found, prose = [], []
    for i, part in enumerate(re.split(r"^[ \t]*```[^\n]*\n", text, flags=re.M)):
        if i % 2:  # inside a fence
            found += commands_in_text(part)
        else:
            prose.append(part)
    for span in re.findall(r"`([^`]+)`", "\n".join(prose)):
        found += commands_in_text(span.replace("\n", " "), prose=True)
    return found


def flag_problems(argv: list[str], where: str, complete: bool = True) -> list[str]:
    """What is wrong with a coop command line: an unknown subcommand, a flag its parser does not have (exactly:
    no abbreviations), a flag without its value (followed by another flag, or last in a complete command line) or a
    switch given one."""
    sub = argv[1]
    parser = SUBPARSERS.get(sub)
    if parser is None:
        return [f"{where}: coop has no subcommand {sub!r}: {shlex.join(argv)}"]
    known = parser._option_string_actions
    problems, i = [], 2
    while i < len(argv):
        word = argv[i]
        if word.startswith("--"):
            name, eq, _ = word.partition("=")
            action = known.get(name)
            if action is None:
                problems.append(f"{where}: coop {sub} has no flag {name}: {shlex.join(argv)}")
            elif action.nargs == 0 and eq:
                problems.append(f"{where}: coop {sub} {name} takes no value: {shlex.join(argv)}")
            elif action.nargs != 0 and not eq:
                if (i + 1 >= len(argv) and complete) or (i + 1 < len(argv) and argv[i + 1].startswith("--")):
                    problems.append(f"{where}: coop {sub} {name} needs a value: {shlex.join(argv)}")
                else:
                    i += 1
        i += 1
    return problems


# ------------------------------------------------------------------------------------------- the files' commands


def _load_yaml_docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def compose_interpolate(value: str) -> str:
    """Compose's variable interpolation with every variable unset: ${V:-default} -> default, ${V:+alt} -> ''."""

    def one(m: re.Match) -> str:
        op, arg = m.group(2), m.group(3) or ""
        if op in (":-", "-"):
            return arg
        if op in (":?", "?"):
            raise AssertionError(f"compose.yaml requires {m.group(1)} ({arg})")
        return "" if op in (":+", "+") else "VALUE"

    return re.sub(r"\$\{(\w+)(?:(:?[-+?])([^}]*))?\}", one, value)


def _compose(name: str = "compose.yaml") -> dict:
    return yaml.safe_load((DEPLOY / name).read_text())


def compose_commands(file: str = "compose.yaml") -> dict[str, list[str]]:
    """Each compose service's full command line (its entrypoint, the image's `coop` by default, then its command);
    an override file's services take the base's entrypoint."""
    base = _compose()["services"]
    out = {}
    for name, svc in _compose(file)["services"].items():
        entry = svc.get("entrypoint", base[name].get("entrypoint", ["coop"]))
        words = [compose_interpolate(str(w)) for w in [*entry, *svc["command"]]]
        out[name] = as_coop_argv(words)
    return out


def _base_docs() -> list[dict]:
    """The base's manifests (deploy/k8s/*.yaml less the kustomization)."""
    paths = sorted(p for p in (DEPLOY / "k8s").glob("*.yaml") if p.name != "kustomization.yaml")
    return [d for p in paths for d in _load_yaml_docs(p)]


def _deployments() -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in _base_docs() if d["kind"] == "Deployment"}


def k8s_commands() -> dict[str, list[str]]:
    """Each Deployment's container command line, with $(VAR) references checked against the container's env."""
    out = {}
    for name, dep in _deployments().items():
        (container,) = dep["spec"]["template"]["spec"]["containers"]
        env = {e["name"] for e in container.get("env", [])}
        words = [*container["command"], *container.get("args", [])]
        for ref in re.findall(r"\$\((\w+)\)", " ".join(words)):
            assert ref in env, f"k8s {name}: $({ref}) is not in the container's env (it would stay literal)"
        out[name] = as_coop_argv([re.sub(r"\$\(\w+\)", "VALUE", w) for w in words])
    return out


def read_unit(path: Path) -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # systemd keys are case-sensitive
    unit.read_string(path.read_text())
    return unit


def _env_file() -> dict[str, str]:
    pairs = (line.split("=", 1) for line in (DEPLOY / "systemd" / "coop.env").read_text().splitlines())
    return {k: v for k, v in (p for p in pairs if len(p) == 2) if k and not k.startswith("#")}


def unit_commands() -> dict[str, list[str]]:
    """Each unit's ExecStart, its ${VAR} and $VAR references checked against the EnvironmentFile's variables."""
    env = _env_file()
    out = {}
    for path in UNITS:
        exec_start = read_unit(path)["Service"]["ExecStart"]
        for ref in re.findall(r"\$\{(\w+)\}|\$(\w+)", exec_start):
            var = ref[0] or ref[1]
            assert var in env, f"{path.name}: ExecStart uses ${var}, which deploy/systemd/coop.env does not set"
        out[path.name] = as_coop_argv(shlex.split(expand_placeholders(exec_start)))
    return out


def env_file_commands() -> list[list[str]]:
    """COOP_ROLE_FLAGS=... lines of coop.env, set or in comments, as the command lines they extend."""
    found = []
    for m in re.finditer(r"^#?\s*COOP_(ROUTER|REPLAY|LEARNER|ACTOR)_FLAGS=(.*)$", (DEPLOY / "systemd" / "coop.env").read_text(), re.M):
        found.append(["coop", m.group(1).lower(), *shlex.split(m.group(2))])
    return found


def all_commands() -> list[tuple[str, list[str], bool]]:
    """(where, argv, complete) of every coop command line in deploy/: structured files read as such, the rest as
    text (commands_in_text)."""
    out: list[tuple[str, list[str], bool]] = []
    out += [(f"deploy/compose.yaml service {k}", v, True) for k, v in compose_commands().items()]
    out += [(f"deploy/compose.open.yaml service {k}", v, True) for k, v in compose_commands("compose.open.yaml").items()]
    out += [(f"deploy/k8s deployment {k}", v, True) for k, v in k8s_commands().items()]
    out += [(f"deploy/systemd/{k}", v, True) for k, v in unit_commands().items()]
    out += [("deploy/systemd/coop.env", v, False) for v in env_file_commands()]
    texts = [*SHELL_SCRIPTS, *DOCKERFILES, *UNITS, *DEPLOY.glob("*.toml"), *DEPLOY.rglob("*.yaml")]
    for path in texts:  # comments, scripts, usage lines
        lines = path.read_text()
        if path.suffix == ".yaml":  # the manifests' own commands are read structurally above
            lines = "\n".join(line for line in lines.splitlines() if line.lstrip().startswith("#"))
        out += [(str(path.relative_to(REPO)), v, c) for v, c in commands_in_text(lines)]
    out += [("deploy/README.md", v, c) for v, c in commands_in_markdown((DEPLOY / "README.md").read_text())]
    return out


def test_the_flag_checker_catches_typos_and_missing_values():
    assert flag_problems(["coop", "actor", "--run-id", "x", "--connect", "tcp/h:7447"], "t") == []
    assert flag_problems(["coop", "actor", "--no-shared-memory", "--connect=tcp/h:1"], "t") == []
    assert "no flag --conect" in flag_problems(["coop", "actor", "--conect", "tcp/h:7447"], "t")[0]
    assert "no flag --actor" in flag_problems(["coop", "actor", "--actor", "3"], "t")[0]  # abbreviations are typos too
    assert "needs a value" in flag_problems(["coop", "learner", "--device", "--resume"], "t")[0]
    assert "needs a value" in flag_problems(["coop", "learner", "--device"], "t")[0]
    assert flag_problems(["coop", "learner", "--device"], "t", complete=False) == []  # prose naming a flag
    assert "takes no value" in flag_problems(["coop", "learner", "--resume=1"], "t")[0]
    assert "no subcommand" in flag_problems(["coop", "routr", "--listen", "x"], "t")[0]
    # text extraction: continuation lines, expansions, trailing comments, operators, wrappers
    text = 'srun -n 4 \\\n  coop actor --run-id "$ID" --connect tcp/${HOST}:7447 & # and so on\n'
    text += "deploy/learner.sh /runs/x --device $(pick) --mode client  # resumes\n"
    text += "deploy/launch_actors.sh 8 --config c.toml --run-id r\n"
    text += "# e.g. `coop status --run-id r` or coop replay --listen\n"
    assert commands_in_text(text) == [
        (["coop", "actor", "--run-id", "VALUE", "--connect", "tcp/VALUE:7447"], True),
        (["coop", "learner", "--run-dir", "/runs/x", "--device", "VALUE", "--mode", "client"], True),
        (["coop", "actor", "--config", "c.toml", "--run-id", "r"], True),
        (["coop", "status", "--run-id", "r"], False),
        (["coop", "replay", "--listen"], False),
    ]
    assert compose_interpolate("${A:-tcp/router:7447} ${B:+x.json5} /runs/${C}") == "tcp/router:7447  /runs/VALUE"


def test_every_coop_flag_in_deploy_exists():
    commands = all_commands()
    problems = [p for where, argv, complete in commands for p in flag_problems(argv, where, complete)]
    assert problems == [], "\n".join(problems)
    # the extraction found the commands it should (so an empty pass means something)
    seen = {(where.split(" ")[0], argv[1]) for where, argv, _ in commands}
    for source in ("deploy/compose.yaml", "deploy/k8s", "deploy/slurm/coop.sbatch", "deploy/README.md"):
        assert {sub for w, sub in seen if w == source} >= set(ROLES), source
    assert {argv[1] for where, argv, _ in commands if where.startswith("deploy/systemd/coop-")} == set(ROLES)


def test_scaled_actors_take_no_actor_id_numbered_ones_their_instance():
    """Scaled actors (compose --scale, Deployment replicas, srun tasks) are identical copies with the shared actor
    role: `coop actor` picks its own id (issue 15), so a fixed --actor-id would give them all the same one. A systemd
    instance coop-actor@K is numbered: actor K, with actor-K's own credentials (`coop credentials --actors N`)."""
    actors = [compose_commands()["actor"], k8s_commands()["coop-actor"]]
    sbatch = commands_in_text((DEPLOY / "slurm" / "coop.sbatch").read_text())
    actors += [argv for argv, complete in sbatch if argv[1] == "actor" and complete]
    assert len(actors) == 3
    for argv in actors:
        assert "--actor-id" not in argv, argv
    unit = unit_commands()["coop-actor@.service"]
    assert unit[unit.index("--actor-id") + 1] == "%i"
    assert unit[unit.index("--zenoh-config") + 1] == "/etc/coop-rl/credentials/actor-%i/actor-%i.json5"


# ------------------------------------------------------------------------------------------------------- compose


def test_compose_services_volume_and_endpoint():
    compose = _compose()
    services = compose["services"]
    assert set(services) == set(ROLES)
    cmds = compose_commands()
    assert all(cmds[r][1] == r for r in ROLES), cmds
    # the router publishes its port; everyone else is its client, at the service's name
    assert any(str(p).endswith(":7447") for p in services["router"]["ports"])
    router_listen = cmds["router"][cmds["router"].index("--listen") + 1]
    assert router_listen == "tcp/0.0.0.0:7447"
    for role in ("replay", "learner", "actor"):
        argv = cmds[role]
        assert argv[argv.index("--connect") + 1] == "tcp/router:7447" and argv[argv.index("--mode") + 1] == "client"
        assert argv[argv.index("--run-id") + 1] == "run1"
    # scalable actors: nothing that two copies of the service cannot share
    actor = services["actor"]
    assert "container_name" not in actor and "ports" not in actor and "hostname" not in actor
    # the run directory: a named volume, mounted where the learner's and the replay server's --run-dir point
    assert "runs" in compose["volumes"]
    for role in ("learner", "replay"):
        mounts = {v.split(":")[1]: v.split(":")[0] for v in services[role]["volumes"]}
        assert mounts.get("/runs") == "runs", services[role]["volumes"]
        argv = cmds[role]
        assert argv[argv.index("--run-dir") + 1] == "/runs/run1"
    # the images it builds exist; the learner's entrypoint is a script of this repository, executable
    assert (DEPLOY / services["router"]["build"]["context"] / services["router"]["build"]["dockerfile"]).is_file()
    entry = services["learner"]["entrypoint"][0]
    assert entry.startswith(IMAGE_ROOT + "/")
    script = REPO / entry.removeprefix(IMAGE_ROOT + "/")
    assert script.is_file() and os.access(script, os.X_OK)


def test_compose_gpu_override_reserves_a_gpu_with_the_cuda_image():
    learner = yaml.safe_load((DEPLOY / "compose.gpu.yaml").read_text())["services"]["learner"]
    (device,) = learner["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    assert (DEPLOY / learner["build"]["context"] / learner["build"]["dockerfile"]).resolve() == DEPLOY / "docker" / "Dockerfile.cuda"


# ---------------------------------------------------------------------------------------------------- kubernetes


def test_k8s_manifests_have_the_parts_of_a_run():
    docs = _base_docs()
    kinds = {(d["kind"], d["metadata"]["name"]) for d in docs}
    deployments = _deployments()
    assert set(deployments) == {f"coop-{r}" for r in ROLES}
    assert {k for k, _ in kinds} >= {"Deployment", "Service", "ConfigMap", "PersistentVolumeClaim"}
    cmds = k8s_commands()
    assert all(cmds[f"coop-{r}"][1] == r for r in ROLES)
    # every Deployment selects its own pods; the singletons are never two at once
    for name, dep in deployments.items():
        labels = dep["spec"]["template"]["metadata"]["labels"]
        assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
    for name in ("coop-replay", "coop-learner"):
        assert deployments[name]["spec"]["replicas"] == 1 and deployments[name]["spec"]["strategy"]["type"] == "Recreate"
    # the actor count is the actor Deployment's replicas
    replicas = deployments["coop-actor"]["spec"]["replicas"]
    assert isinstance(replicas, int) and replicas >= 1
    # the router's Service: port 7447, onto the router pods' container port
    (service,) = [d for d in docs if d["kind"] == "Service"]
    assert service["metadata"]["name"] == "coop-router"
    (port,) = service["spec"]["ports"]
    assert port["port"] == 7447 and port.get("protocol", "TCP") == "TCP"
    router = deployments["coop-router"]["spec"]["template"]
    assert service["spec"]["selector"].items() <= router["metadata"]["labels"].items()
    (container,) = router["spec"]["containers"]
    assert {p["name"]: p["containerPort"] for p in container["ports"]}[port["targetPort"]] == 7447
    # the endpoint the components connect to is that Service
    run_cm = next(d for d in docs if d["kind"] == "ConfigMap" and d["metadata"]["name"] == "coop-run")
    assert run_cm["data"]["COOP_ENDPOINT"] == "tcp/coop-router:7447"


def test_k8s_references_resolve():
    """Every ConfigMap key, PersistentVolumeClaim and kustomization file a manifest names exists."""
    docs = _base_docs()
    configmaps = {d["metadata"]["name"]: d["data"] for d in docs if d["kind"] == "ConfigMap"}
    claims = {d["metadata"]["name"] for d in docs if d["kind"] == "PersistentVolumeClaim"}
    used_claims = set()
    for name, dep in _deployments().items():
        spec = dep["spec"]["template"]["spec"]
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for c in spec["containers"]:
            for e in c.get("env", []):
                ref = e.get("valueFrom", {}).get("configMapKeyRef")
                if ref:
                    assert ref["key"] in configmaps.get(ref["name"], {}), f"{name}: {ref}"
            for m in c.get("volumeMounts", []):
                assert m["name"] in volumes, f"{name}: volume {m['name']} is mounted but not defined"
        for v in volumes.values():
            if "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims, f"{name}: {v}"
                used_claims.add(v["persistentVolumeClaim"]["claimName"])
            if "configMap" in v:
                assert v["configMap"]["name"] in configmaps, f"{name}: {v}"
    assert used_claims == claims
    # the learner's run directory is on a claim; the recipe the components read is the ConfigMap's
    learner = _deployments()["coop-learner"]["spec"]["template"]["spec"]
    (c,) = learner["containers"]
    assert {m["mountPath"] for m in c["volumeMounts"]} >= {"/runs", "/etc/coop-rl"}
    kustomization = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == sorted(p.name for p in (DEPLOY / "k8s").glob("*.yaml") if p.name != "kustomization.yaml")
    for component in ("gpu", "tls", "open"):
        comp = yaml.safe_load((DEPLOY / "k8s" / component / "kustomization.yaml").read_text())
        assert comp["kind"] == "Component"
        for patch in comp["patches"]:
            assert (DEPLOY / "k8s" / component / patch["path"]).is_file()


def test_k8s_recipe_is_the_fetch_push_recipe_and_resolves():
    cm = next(d for d in _base_docs() if d["kind"] == "ConfigMap" and d["metadata"]["name"] == "coop-recipe")
    text = cm["data"]["recipe.toml"]
    assert text == (DEPLOY / "fetch_push.toml").read_text(), "k8s/configmap.yaml's recipe.toml is stale: copy deploy/fetch_push.toml"
    for sections in COMPONENT_SECTIONS.values():
        resolve(sections, None, tomllib.loads(text))


def test_k8s_gpu_and_tls_components():
    gpu = _load_yaml_docs(DEPLOY / "k8s" / "gpu" / "learner-gpu.yaml")
    (patch,) = gpu
    assert patch["kind"] == "Deployment" and patch["metadata"]["name"] == "coop-learner"
    (c,) = patch["spec"]["template"]["spec"]["containers"]
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1 and c["image"].endswith(":cuda")
    assert {e["name"]: e["value"] for e in c["env"]}["COOP_DEVICE"] == "cuda"
    (tls,) = _load_yaml_docs(DEPLOY / "k8s" / "tls" / "tls-patch.yaml")  # the credentials carry TLS: endpoints only
    assert (tls["kind"], tls["metadata"]["name"]) == ("ConfigMap", "coop-run")
    assert tls["data"] == {"COOP_LISTEN": "tls/0.0.0.0:7447", "COOP_ENDPOINT": "tls/coop-router:7447"}
    opened = {d["metadata"]["name"]: d for d in _load_yaml_docs(DEPLOY / "k8s" / "open" / "open-patch.yaml")}
    assert set(opened) == {f"coop-{r}" for r in ROLES}
    for role in ROLES:
        (c,) = opened[f"coop-{role}"]["spec"]["template"]["spec"]["containers"]
        env = {e["name"]: e["value"] for e in c["env"]}
        assert env["COOP_ZENOH_CONFIG"] == "" and env.get("COOP_ROUTER_OPEN", "--open-run") == "--open-run"
    assert "COOP_ROUTER_OPEN" in {e["name"] for e in opened["coop-router"]["spec"]["template"]["spec"]["containers"][0]["env"]}


def test_a_missing_tool_skips_and_under_its_switch_fails(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no tool at all
    monkeypatch.delenv("COOP_REQUIRE_KUBECTL", raising=False)
    with pytest.raises(pytest.skip.Exception, match="kubectl is not installed"):
        require_tool("kubectl", "COOP_REQUIRE_KUBECTL", "why")
    monkeypatch.setenv("COOP_REQUIRE_KUBECTL", "1")
    with pytest.raises(pytest.fail.Exception, match="COOP_REQUIRE_KUBECTL=1 but kubectl is not installed"):
        require_tool("kubectl", "COOP_REQUIRE_KUBECTL", "why")
    (tmp_path / "kubectl").write_text("#!/bin/sh\n")
    (tmp_path / "kubectl").chmod(0o755)
    assert require_tool("kubectl", "COOP_REQUIRE_KUBECTL", "why") == str(tmp_path / "kubectl")


def test_kustomize_renders_the_base_and_its_components(tmp_path):
    require_tool("kubectl", "COOP_REQUIRE_KUBECTL", "it renders the kustomization offline")
    base = subprocess.run(["kubectl", "kustomize", str(DEPLOY / "k8s")], capture_output=True, text=True, timeout=60)
    assert base.returncode == 0, base.stderr
    assert {d["kind"] for d in yaml.safe_load_all(base.stdout)} >= {"Deployment", "Service", "ConfigMap", "PersistentVolumeClaim"}
    overlay = tmp_path / "overlay"
    overlay.mkdir()
    rel = os.path.relpath(DEPLOY / "k8s", overlay)  # kustomize takes relative paths only
    (overlay / "kustomization.yaml").write_text(f"resources: [{rel}]\ncomponents: [{rel}/gpu, {rel}/tls]\n")
    both = subprocess.run(["kubectl", "kustomize", str(overlay)], capture_output=True, text=True, timeout=60)
    assert both.returncode == 0, both.stderr
    deps = {d["metadata"]["name"]: d for d in yaml.safe_load_all(both.stdout) if d["kind"] == "Deployment"}
    learner = deps["coop-learner"]["spec"]["template"]["spec"]
    assert learner["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert learner["containers"][0]["image"] == "coop-rl:cuda"
    assert {v["name"] for v in learner["volumes"]} == {"credentials", "recipe", "runs"}  # merged, not replaced
    assert deps["coop-actor"]["spec"]["template"]["spec"]["containers"][0]["image"] == "coop-rl:cpu"


# -------------------------------------------------------------------------------------------------------- docker


def _joined_lines(path: Path) -> list[str]:
    return path.read_text().replace("\\\n", " ").splitlines()


def _readme_install() -> tuple[str, str]:
    """(torch pin, extras) of the README's install command."""
    m = re.search(r'pip install (torch==[\w.]+) -e "\.\[([\w,]+)\]"', (REPO / "README.md").read_text())
    assert m, "README.md has no `pip install torch==X -e \".[EXTRAS]\"` line"
    return m.group(1), m.group(2)


# What .ci/run installs for the test suite only, not to run coop: iproute2 (`ip netns`) for tests/multihost/, openssl
# (the TLS tests' CA), systemd (systemd-analyze verifies the units), slurm-wlm and munge (tests/e2e/test_slurm.py).
CI_TEST_ONLY_APT = {"iproute2", "openssl", "systemd", "slurm-wlm", "munge"}


def _apt_packages(lines: list[str]) -> set[str]:
    pkgs = set()
    for line in lines:
        for m in re.finditer(r"apt-get install ([^&|;>]*)", line):
            pkgs |= {w for w in m.group(1).split() if not w.startswith("-")}
    return pkgs


def _stages(dockerfile: Path) -> dict[str, list[str]]:
    """Each build stage's instruction lines (comments dropped, continuations joined), by its `AS` name."""
    stages: dict[str, list[str]] = {}
    name = ""
    for line in _joined_lines(dockerfile):
        if line.lstrip().startswith("#") or not line.strip():
            continue
        m = re.match(r"FROM \S+(?: AS (\w+))?", line)
        if m:
            name = m.group(1) or f"stage{len(stages)}"
            stages[name] = []
        stages[name].append(line)
    return stages


def test_the_cpu_images_actor_target_is_torch_free():
    """`--target actor`: the plain install (an extra at most from those a simulator host needs) and no torch; the full
    image stays the default (last) target."""
    stages = _stages(DEPLOY / "docker" / "Dockerfile")
    assert list(stages)[-1] == "full" and "actor" in stages
    actor = stages["actor"]
    assert actor[0] == "FROM base AS actor" and stages["full"][0] == "FROM base AS full"
    pip = [line for line in actor if "pip install" in line]
    assert len(pip) == 1 and "torch" not in " ".join(actor).replace("find_spec('torch') is None", "")
    assert re.search(r'pip install -e "\.\$\{COOP_EXTRAS:\+\[\$COOP_EXTRAS\]\}"', pip[0]), pip[0]
    (arg,) = [line for line in actor if line.startswith("ARG COOP_EXTRAS")]
    assert arg == 'ARG COOP_EXTRAS=""'  # the plain install unless a build asks for an extra
    assert "find_spec('torch') is None" in pip[0]  # the build fails if any dependency pulled torch in
    # both targets build on the base (the repository's place, the run volume) and run as the unprivileged user
    assert f"WORKDIR {IMAGE_ROOT}" in stages["base"] and 'VOLUME ["/runs"]' in stages["base"]
    for target in ("actor", "full"):
        assert stages[target][-1] == "USER 1000:1000", target


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_installs_what_the_readme_and_ci_install(dockerfile):
    torch_pin, extras = _readme_install()
    lines = [line for line in _joined_lines(dockerfile) if not line.lstrip().startswith("#")]
    pip = [line for line in lines if "pip install" in line]
    assert any(torch_pin in line for line in pip), f"{dockerfile.name}: no `pip install {torch_pin}`"
    assert any(f'-e ".[{extras}]"' in line for line in pip), f"{dockerfile.name}: no `pip install -e \".[{extras}]\"`"
    assert torch_pin in (REPO / ".ci" / "run").read_text()
    ci_lines = _joined_lines(REPO / ".ci" / "run")
    assert _apt_packages(lines) == _apt_packages(ci_lines) - CI_TEST_ONLY_APT != set()
    assert any(re.match(r"ENV\b.*\bMUJOCO_GL=osmesa\b", line) for line in lines)
    assert any("MUJOCO_GL=osmesa" in line for line in ci_lines)
    # a base image whose Python the project supports
    m = re.search(r"^FROM python:(\d+)\.(\d+)", dockerfile.read_text(), re.M)
    assert m, f"{dockerfile.name}: not FROM python:X.Y"
    lowest = re.search(r'requires-python = ">=(\d+)\.(\d+)"', (REPO / "pyproject.toml").read_text())
    assert (int(m.group(1)), int(m.group(2))) >= (int(lowest.group(1)), int(lowest.group(2)))
    assert any(line.strip() == 'ENTRYPOINT ["coop"]' for line in lines)
    assert any(line.startswith("WORKDIR " + IMAGE_ROOT) for line in lines)


def test_the_cpu_image_takes_a_cpu_torch_and_the_cuda_image_a_cuda_one():
    cpu, cuda = (p.read_text() for p in DOCKERFILES)
    assert "whl/cpu" in cpu and "torch.version.cuda is None" in cpu
    assert "whl/cpu" not in cuda and "assert torch.version.cuda" in cuda


def test_dockerignore_keeps_secrets_and_runs_out_of_the_image():
    ignored = {line.strip().rstrip("/") for line in (REPO / ".dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")}
    assert {".git", "runs", "deploy/certs", "deploy/credentials"} <= ignored
    # and nothing the build needs
    assert not ignored & {"pyproject.toml", "README.md", "deploy", "coop", "common"}


# ------------------------------------------------------------------------------------------------ shell and SLURM


@pytest.mark.parametrize("script", SHELL_SCRIPTS, ids=lambda p: p.name)
def test_shell_scripts_parse(script):
    shell = "sh" if script.read_text().startswith("#!/bin/sh") else "bash"
    proc = subprocess.run([shell, "-n", str(script)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    if script.suffix == ".sh":
        assert os.access(script, os.X_OK), f"{script} is not executable"


def test_sbatch_is_a_heterogeneous_job_with_its_directives_first():
    lines = (DEPLOY / "slurm" / "coop.sbatch").read_text().splitlines()
    first_command = next(i for i, line in enumerate(lines) if line.strip() and not line.startswith("#"))
    directives = [i for i, line in enumerate(lines) if line.startswith("#SBATCH")]
    assert directives and max(directives) < first_command, "sbatch stops reading #SBATCH lines at the first command"
    text = "\n".join(lines)
    head, _, tail = text.partition("#SBATCH hetjob")
    assert tail, "no hetjob separator"
    assert "--gres=gpu" in head and "--gres" not in tail  # the GPU for component 0, the learner's
    # sbatch (Slurm 22.05) passes component 0's --mem on to the later components, where it clashes with their
    # --mem-per-cpu: the job is refused at submission (tests/e2e/test_slurm.py submits it for real)
    assert "--mem=" not in head and "--mem-per-cpu=" in head and "--mem-per-cpu=" in tail
    assert re.search(r"srun --het-group=1\b[^\n]*\n\s*coop actor", text)


def _fake_coop(tmp_path: Path) -> tuple[Path, Path]:
    argv_file = tmp_path / "argv"
    fake = tmp_path / "coop"
    fake.write_text(f'#!/bin/sh\nprintf "%s\\n" "$@" > {argv_file}\n')
    fake.chmod(0o755)
    return fake, argv_file


def test_learner_sh_resumes_only_when_the_run_has_a_checkpoint(tmp_path):
    fake, argv_file = _fake_coop(tmp_path)
    run_dir = tmp_path / "run"
    env = dict(os.environ, COOP=str(fake))

    def run() -> list[str]:
        proc = subprocess.run([str(DEPLOY / "learner.sh"), str(run_dir), "--run-id", "r"], env=env, capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stderr
        return argv_file.read_text().splitlines()

    assert run() == ["learner", "--run-dir", str(run_dir), "--run-id", "r"]  # first start: nothing to resume
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "env_steps_000001000.pt").write_bytes(b"")
    assert run() == ["learner", "--run-dir", str(run_dir), "--resume", "--run-id", "r"]
    usage = subprocess.run([str(DEPLOY / "learner.sh")], env=env, capture_output=True, text=True, timeout=30)
    assert usage.returncode == 2 and "usage" in usage.stderr


# ------------------------------------------------------------------------------------------------------- systemd


def test_systemd_units():
    names = {p.name for p in UNITS}
    assert names == {"coop-router.service", "coop-replay.service", "coop-learner.service", "coop-actor@.service"}
    env = _env_file()
    assert {"COOP_RUN_ID", "COOP_CONFIG", "COOP_ENDPOINT"} <= set(env)
    for path in UNITS:
        unit = read_unit(path)
        assert {"Unit", "Service", "Install"} <= set(unit.sections()), path.name
        service = unit["Service"]
        assert service["EnvironmentFile"] == "/etc/coop-rl/coop.env"
        assert unit["Install"]["WantedBy"] == "multi-user.target"
        assert service["WorkingDirectory"] == IMAGE_ROOT  # where deploy/... paths resolve
        program = shlex.split(service["ExecStart"])[0]
        assert os.path.isabs(program) and os.path.basename(program) in ("coop", "learner.sh"), path.name
        if os.path.basename(program) == "learner.sh":
            assert (REPO / program.removeprefix(IMAGE_ROOT + "/")).is_file()
    cmds = unit_commands()
    assert {argv[1] for argv in cmds.values()} == set(ROLES)
    # the learner and the replay server share the run directory
    dirs = {n: argv[argv.index("--run-dir") + 1] for n, argv in cmds.items() if "--run-dir" in argv}
    assert dirs["coop-learner.service"] == dirs["coop-replay.service"]


def test_systemd_analyze_verifies_the_units(tmp_path):
    """The units as systemd reads them, with the install paths moved under tmp_path (verify checks that ExecStart's
    program exists and is executable)."""
    require_tool("systemd-analyze", "COOP_REQUIRE_SYSTEMD_ANALYZE", "it verifies the units")
    root = tmp_path / "opt"
    (root / "venv" / "bin").mkdir(parents=True)
    (root / "venv" / "bin" / "coop").write_text("#!/bin/sh\n")
    (root / "venv" / "bin" / "coop").chmod(0o755)
    (root / "deploy").mkdir()
    shutil.copy2(DEPLOY / "learner.sh", root / "deploy" / "learner.sh")
    units = []
    for path in UNITS:
        text = path.read_text().replace(IMAGE_ROOT, str(root)).replace("/etc/coop-rl/coop.env", str(DEPLOY / "systemd" / "coop.env"))
        name = path.name.replace("@.service", "@1.service")  # an instance of the template
        (tmp_path / name).write_text(text)
        units.append(name)
    proc = subprocess.run(["systemd-analyze", "verify", *units], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stderr.strip() == "", proc.stderr


def test_readme_walks_through_two_machines_and_each_launcher():
    text = (DEPLOY / "README.md").read_text()
    for heading in ("Two machines", "Docker", "Compose", "Kubernetes", "SLURM", "systemd"):
        assert re.search(rf"^#{{2,}} .*{heading}", text, re.M), heading
    assert load_toml(DEPLOY / "fetch_push.toml")  # the recipe every launcher defaults to


# ---------------------------------------------------------------------------------------------- secure by default
# Each recipe starts authenticated by default (issue 29): every component runs with its own role's file of `coop
# credentials` and sees no other role's (a container or pod mounts its role's directory only; a systemd unit cannot
# read the others'); an open run is there only where asked for by name.

MOUNT = "/run/secrets/coop-rl"  # where a compose service or a pod sees its role's credentials directory
SYSTEMD_CREDENTIALS = "/etc/coop-rl/credentials"  # coop.env's `coop credentials --out`


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    """`coop credentials` as the README makes them for compose and Kubernetes (without --tls: the same layout)."""
    from coop.cli import main

    out = tmp_path_factory.mktemp("deploy") / "credentials"
    assert main(["credentials", "--run-id", "push1", "--out", str(out), "--mount", MOUNT, "--router-host", "router"]) == 0
    return out


def compose_mounts(service: dict) -> dict[str, str]:
    """A compose service's bind mounts and volumes as {container path: source}, with compose's defaults."""
    out = {}
    for v in service.get("volumes", []):
        source, target = compose_interpolate(v).split(":")[:2]
        out[target] = source
    return out


def k8s_mounts(deployment: dict) -> dict[str, str]:
    """A Deployment's container mounts as {container path: 'secret:NAME' | 'configMap:NAME' | 'claim:NAME'}."""
    spec = deployment["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in spec["volumes"]}
    (c,) = spec["containers"]
    out = {}
    for m in c["volumeMounts"]:
        v = volumes[m["name"]]
        kind = next(k for k in ("secret", "configMap", "persistentVolumeClaim") if k in v)
        name = v[kind].get("secretName") or v[kind].get("name") or v[kind].get("claimName")
        out[m["mountPath"]] = f"{kind}:{name}"
    return out


def _assert_authenticated(argv: list[str], role: str, host_file: Path, where: str) -> None:
    """`argv` (a component's command line as its recipe runs it) uses its role's file, found on the host at
    `host_file`, says no --open-run, and for the router, authenticates who connects."""
    from common.config import ZenohConfig
    from common.transport import unauthenticated_listeners, zenoh_config

    assert "--open-run" not in argv, f"{where}: {shlex.join(argv)}"
    assert host_file.is_file(), f"{where}: {host_file} is not a file of `coop credentials`"
    assert host_file.parent.name == role and host_file.name == f"{role}.json5", where
    if role == "router":
        listen = [argv[argv.index("--listen") + 1]] if "--listen" in argv else []
        cfg = zenoh_config(ZenohConfig(zenoh_config=str(host_file), listen=listen, mode="router"))
        assert unauthenticated_listeners(cfg) == [], f"{where}: the router would admit anyone"


def test_compose_starts_authenticated_each_service_mounting_its_own_role_only(credentials):
    services, cmds = _compose()["services"], compose_commands()
    assert set(services) == set(ROLES)
    for role, svc in services.items():
        argv = cmds[role]
        path = argv[argv.index("--zenoh-config") + 1]
        mounts = compose_mounts(svc)
        creds = {t: src for t, src in mounts.items() if "credentials" in src}
        assert creds == {MOUNT: f"./credentials/{role}"}, f"compose {role}: {svc.get('volumes')}"  # its own only
        assert path == f"{MOUNT}/{role}.json5"
        _assert_authenticated(argv, role, credentials / role / f"{role}.json5", f"deploy/compose.yaml {role}")
    # the open override, asked for by name: the same commands less the credentials, the router's --open-run
    opened = compose_commands("compose.open.yaml")
    for role, argv in cmds.items():
        i = argv.index("--zenoh-config")
        assert opened[role] == argv[:i] + argv[i + 2 :] + (["--open-run"] if role == "router" else []), role


def test_k8s_starts_authenticated_each_pod_mounting_its_own_roles_secret_only(credentials):
    deployments = _deployments()
    configmaps = {d["metadata"]["name"]: d["data"] for d in _base_docs() if d["kind"] == "ConfigMap"}
    secrets_seen = set()
    for role in ROLES:
        dep = deployments[f"coop-{role}"]
        (c,) = dep["spec"]["template"]["spec"]["containers"]
        env = {e["name"]: e["value"] if "value" in e else configmaps[e["valueFrom"]["configMapKeyRef"]["name"]][
            e["valueFrom"]["configMapKeyRef"]["key"]] for e in c["env"]}
        argv = as_coop_argv([re.sub(r"\$\((\w+)\)", lambda m, env=env: env[m.group(1)], w) for w in [*c["command"], *c["args"]]])
        mounts = k8s_mounts(dep)
        secrets_mounted = {t: v for t, v in mounts.items() if v.startswith("secret:")}
        assert secrets_mounted == {MOUNT: f"secret:coop-credentials-{role}"}, f"k8s {role}: {mounts}"
        secrets_seen.add(secrets_mounted[MOUNT])
        assert argv[argv.index("--zenoh-config") + 1] == f"{MOUNT}/{role}.json5"
        # the Secret is made from that role's directory (kustomization.yaml and the README say how): its files
        _assert_authenticated(argv, role, credentials / role / f"{role}.json5", f"deploy/k8s/{role}.yaml")
        if role == "router":
            assert env["COOP_ROUTER_OPEN"] == "--no-open-run"
    assert len(secrets_seen) == len(ROLES)
    line = "kubectl create secret generic coop-credentials-$role --from-file=deploy/credentials/$role"
    for text in ((DEPLOY / "README.md").read_text(), (DEPLOY / "k8s" / "kustomization.yaml").read_text()):
        assert line in text and "--mount " + MOUNT in text


def test_systemd_starts_authenticated_each_unit_reading_its_own_role_only(credentials, tmp_path):
    env = _env_file()
    cmds = unit_commands()
    dirs = ("router", "replay", "learner", "actor", "status", "ca-private")
    # coop-actor@K: actor K's own credentials (`coop credentials --actors N`), and nothing else of the directory
    from coop.cli import main

    per_actor = tmp_path / "credentials"
    assert main(["credentials", "--run-id", "push1", "--out", str(per_actor), "--actors", "3"]) == 0
    service = read_unit(DEPLOY / "systemd" / "coop-actor@.service")["Service"]
    words = shlex.split(re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: env[m.group(1) or m.group(2)], service["ExecStart"]))
    argv = as_coop_argv(words)
    assert argv[argv.index("--zenoh-config") + 1] == f"{SYSTEMD_CREDENTIALS}/actor-%i/actor-%i.json5"
    assert "InaccessiblePaths" not in service and service["TemporaryFileSystem"] == f"{SYSTEMD_CREDENTIALS}:ro"
    assert service["BindReadOnlyPaths"] == f"-{SYSTEMD_CREDENTIALS}/actor-%i"
    instance = [w.replace("%i", "2").replace(SYSTEMD_CREDENTIALS, str(per_actor)) for w in argv]
    _assert_authenticated(instance, "actor-2", Path(instance[instance.index("--zenoh-config") + 1]), "coop-actor@2")
    assert instance[instance.index("--actor-id") + 1] == "2"
    for path in UNITS:
        if path.name == "coop-actor@.service":
            continue
        service = read_unit(path)["Service"]
        exec_start = service["ExecStart"]
        words = shlex.split(re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: env[m.group(1) or m.group(2)], exec_start))
        role = cmds[path.name][1]
        argv = as_coop_argv(words[words.index(role) - 1 :] if os.path.basename(words[0]) == "coop" else words)
        file = argv[argv.index("--zenoh-config") + 1]
        assert file == f"{SYSTEMD_CREDENTIALS}/{role}/{role}.json5", path.name
        _assert_authenticated(argv, role, credentials / role / f"{role}.json5", f"deploy/systemd/{path.name}")
        hidden = set(service["InaccessiblePaths"].split())
        assert hidden == {f"-{SYSTEMD_CREDENTIALS}/{d}" for d in dirs if d != role}, path.name


def _sbatch_setup(tmp_path: Path, **env: str) -> list[str]:
    """The sbatch script's setup (up to its first component), run with a real `coop` on PATH; what it then gives
    each role (zenoh_config ROLE) and the router (router_open), one per line."""
    text = (DEPLOY / "slurm" / "coop.sbatch").read_text()
    setup = text[: text.index("\ncoop router ")]
    setup += "\nfor r in router replay learner actor; do echo \"$(zenoh_config $r)\"; done; router_open\n"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    (bin_dir / "coop").write_text(f'#!/bin/sh\nexec {sys.executable} -m coop "$@"\n')
    (bin_dir / "coop").chmod(0o755)
    base = {"PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_SUBMIT_DIR": str(REPO), "COOP_HEAD": "gpu001",
            "COOP_RUN_ID": "lift1", "COOP_RUN_DIR": str(tmp_path / "run"), "PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(["bash", "-c", setup], capture_output=True, text=True, env={**base, **env}, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[1:]  # after the script's own first line


def test_slurm_starts_authenticated_with_credentials_made_in_the_run_directory(tmp_path):
    import stat

    out = _sbatch_setup(tmp_path)
    creds = tmp_path / "run" / "credentials"
    assert out == [str(creds / r / f"{r}.json5") for r in ROLES] + ["--no-open-run"]
    for p in [creds, *creds.rglob("*")]:
        assert stat.S_IMODE(p.stat().st_mode) == (0o700 if p.is_dir() else 0o600), p
    for role in ROLES:
        _assert_authenticated(["coop", role, "--listen", "tcp/0.0.0.0:7447"], role, creds / role / f"{role}.json5", "sbatch")
    router = (creds / "router" / "router.json5").read_text()
    assert '"coop/lift1/episodes/*"' in router  # the run's own access control
    assert "tcp/gpu001:7447" in (creds / "actor" / "actor.json5").read_text()  # where the actors' nodes reach it
    # the fixed TLS files (COOP_TLS, with deploy/make_test_ca.sh's certificates) as before; an open run, said so
    assert _sbatch_setup(tmp_path / "t", COOP_TLS="1") == [f"deploy/zenoh/{r}.json5" for r in ROLES] + ["--no-open-run"]
    assert not (tmp_path / "t" / "run").exists()
    assert _sbatch_setup(tmp_path / "o", COOP_OPEN_RUN="1") == [""] * len(ROLES) + ["--open-run"]
