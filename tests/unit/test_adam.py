"""learner/adam.py: the fused Adam step without torch.optim equals torch.optim.Adam(fused=True), bit for bit."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from learner.adam import FusedAdam, fused_kernel_available, make_adam, set_learning_rate

pytestmark = pytest.mark.skipif(not fused_kernel_available(torch.device("cpu")), reason="no fused Adam kernel")


def _net(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(7, 32), torch.nn.ReLU(), torch.nn.Linear(32, 3))


def _train(net, opt, steps: int, seed: int = 0, skip_last_grad: bool = False) -> None:
    g = torch.Generator().manual_seed(seed)
    for k in range(steps):
        x = torch.randn(64, 7, generator=g)
        loss = net(x).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if skip_last_grad and k % 2:
            net[2].bias.grad = None  # a parameter without a gradient this step is left alone, as torch does
        opt.step()


@pytest.mark.parametrize("skip", [False, True])
def test_fused_adam_matches_torch_adam_bit_for_bit(skip):
    a, b = _net(1), _net(1)
    ours, theirs = FusedAdam(a.parameters(), lr=1e-3), torch.optim.Adam(b.parameters(), lr=1e-3, fused=True)
    _train(a, ours, 25, skip_last_grad=skip)
    _train(b, theirs, 25, skip_last_grad=skip)
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_state_dicts_cross_load_both_ways_and_training_goes_on_identically():
    """A checkpoint written with torch's Adam resumes in FusedAdam and the reverse."""
    a, b = _net(2), _net(2)
    theirs, ours = torch.optim.Adam(a.parameters(), lr=1e-3, fused=True), FusedAdam(b.parameters(), lr=1e-3)
    _train(a, theirs, 10)
    b.load_state_dict(a.state_dict())
    ours.load_state_dict(theirs.state_dict())
    _train(a, theirs, 10, seed=1)
    _train(b, ours, 10, seed=1)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    c = _net(3)
    back = torch.optim.Adam(c.parameters(), lr=1e-3, fused=True)
    c.load_state_dict(b.state_dict())
    back.load_state_dict(ours.state_dict())
    _train(b, ours, 5, seed=2)
    _train(c, back, 5, seed=2)
    assert all(torch.equal(p, q) for p, q in zip(b.parameters(), c.parameters(), strict=True))


def test_a_state_dict_for_other_parameters_is_refused():
    ours = FusedAdam(_net(0).parameters(), lr=1e-3)
    other = torch.optim.Adam(torch.nn.Linear(2, 2).parameters(), lr=1e-3).state_dict()
    with pytest.raises(ValueError, match="4 parameters"):
        ours.load_state_dict(other)


def test_make_adam_is_fused_on_cpu():
    assert isinstance(make_adam(_net(0).parameters(), 1e-3, torch.device("cpu")), FusedAdam)


def test_a_learner_update_never_imports_torch_dynamo():
    """The point of FusedAdam: building DDPG and running updates leaves torch._dynamo unimported (1.7 s here)."""
    code = (
        "import sys, torch\n"
        "from common.config import LearnerConfig\n"
        "from learner.ddpg import DDPG\n"
        "d = DDPG(10, 3, 4, 1.0, LearnerConfig(hidden=16, layers=2), torch.device('cpu'))\n"
        "x = torch.randn(8, 13); a = torch.rand(8, 4); r = -torch.ones(8, 1)\n"
        "d.update(x, a, r, x); d.update(x, a, r, x); d.state_dict()\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_state_is_torch_adams_view_of_the_live_moments():
    net = _net(4)
    ours, theirs_net = FusedAdam(net.parameters(), lr=1e-3), _net(4)
    theirs = torch.optim.Adam(theirs_net.parameters(), lr=1e-3, fused=True)
    assert ours.state == {}
    _train(net, ours, 3)
    _train(theirs_net, theirs, 3)
    for (p, s), (q, t) in zip(ours.state.items(), theirs.state.items(), strict=True):
        assert torch.equal(p, q) and all(torch.equal(s[k], t[k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    first = next(iter(net.parameters()))
    ours.state[first]["exp_avg"].zero_()  # a view, not a copy
    assert float(ours.exp_avg[0].abs().sum()) == 0.0


def test_set_learning_rate_on_both_optimisers_returns_the_old_rate():
    for opt in (FusedAdam([torch.nn.Parameter(torch.zeros(3))], 1e-3),
                torch.optim.Adam([torch.nn.Parameter(torch.zeros(3))], lr=1e-3)):
        assert set_learning_rate(opt, 5e-4) == 1e-3
        assert opt.state_dict()["param_groups"][0]["lr"] == 5e-4
