"""deploy/k8s/networkpolicy.yaml read back: a small evaluator of Kubernetes NetworkPolicy semantics (pure) says who
may connect to whom; only the router accepts, only from the run's pods, and the others reach only the router."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

K8S = Path(__file__).resolve().parents[2] / "deploy" / "k8s"
ROLES = ("coop-router", "coop-replay", "coop-learner", "coop-actor")


def _policies() -> list[dict]:
    docs = [d for d in yaml.safe_load_all((K8S / "networkpolicy.yaml").read_text()) if d]
    assert docs and all(d["kind"] == "NetworkPolicy" for d in docs)
    return docs


def _selects(selector: dict, labels: dict) -> bool:
    for key, value in (selector.get("matchLabels") or {}).items():
        if labels.get(key) != value:
            return False
    for expr in selector.get("matchExpressions") or []:
        has = expr["key"] in labels
        if expr["operator"] == "In" and not (has and labels[expr["key"]] in expr["values"]):
            return False
        if expr["operator"] == "NotIn" and has and labels[expr["key"]] in expr["values"]:
            return False
        if expr["operator"] == "Exists" and not has:
            return False
    return True


def _peer_matches(peer: dict, labels: dict | None) -> bool:
    """A `from`/`to` entry against a pod of this namespace (labels) or an address outside (None)."""
    if labels is None:
        return "ipBlock" in peer
    if "ipBlock" in peer:
        return False
    return "podSelector" in peer and "namespaceSelector" not in peer and _selects(peer["podSelector"], labels)


def _port_ok(rule: dict, port: int) -> bool:
    ports = rule.get("ports")
    return not ports or any(p.get("port") == port and p.get("protocol", "TCP") == "TCP" for p in ports)


def allowed(src: str | None, dst: str | None, port: int, policies: list[dict]) -> bool:
    """May `src` open a TCP connection to `dst`:`port`? (None: an address outside the cluster.) A pod selected by any
    policy of a direction allows only what some policy's rule of that direction allows (Kubernetes' semantics)."""
    src_l = {"app.kubernetes.io/name": src} if src else None
    dst_l = {"app.kubernetes.io/name": dst} if dst else None

    def side(labels, kind, peer_labels):
        if labels is None:
            return True  # outside the cluster: not ours to police
        governing = [p for p in policies if kind in p["spec"].get("policyTypes", []) and
                     _selects(p["spec"]["podSelector"], labels)]
        if not governing:
            return True
        key, peers = ("ingress", "from") if kind == "Ingress" else ("egress", "to")
        return any(_port_ok(rule, port) and any(_peer_matches(peer, peer_labels) for peer in rule.get(peers, []))
                   for p in governing for rule in p["spec"].get(key, []))

    return side(src_l, "Egress", dst_l) and side(dst_l, "Ingress", src_l)


def test_only_the_router_accepts_and_only_from_the_runs_pods():
    pol = _policies()
    for role in ROLES[1:]:
        assert allowed(role, "coop-router", 7447, pol), f"{role} -> router"
        assert not allowed(role, "coop-router", 22, pol)
        assert not allowed(None, role, 7447, pol), f"outside -> {role}"
        for other in ROLES[1:]:
            assert not allowed(role, other, 7447, pol), f"{role} -> {other}: a direct peer link"
        assert not allowed("coop-router", role, 7447, pol), f"router -> {role}"
    assert not allowed(None, "coop-router", 7447, pol)  # outsiders only where an ipBlock is added on purpose
    deny = next(p for p in pol if p["metadata"]["name"] == "coop-default-deny")
    assert all(_selects(deny["spec"]["podSelector"], {"app.kubernetes.io/name": r}) for r in ROLES)


def test_the_policy_is_part_of_the_base_and_its_names_match_the_pods():
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert "networkpolicy.yaml" in kust["resources"]
    names = set()
    for f in ("router.yaml", "replay.yaml", "learner.yaml", "actor.yaml"):
        for d in yaml.safe_load_all((K8S / f).read_text()):
            if d and d["kind"] == "Deployment":
                names.add(d["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/name"])
    assert names == set(ROLES)


def test_kubectl_renders_the_base_with_the_policies():
    if shutil.which("kubectl") is None:
        if os.environ.get("COOP_REQUIRE_KUBECTL"):
            pytest.fail("COOP_REQUIRE_KUBECTL is set but kubectl is not installed")
        pytest.skip("kubectl not installed")
    out = subprocess.run(["kubectl", "kustomize", str(K8S)], capture_output=True, text=True, timeout=120, check=True)
    kinds = [d["kind"] for d in yaml.safe_load_all(out.stdout) if d]
    assert kinds.count("NetworkPolicy") == 3
