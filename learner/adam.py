"""Adam as one fused kernel per step, without torch.optim.

`torch.optim.Adam` is the same kernel (`fused=True`) behind a Python class whose methods are wrapped in
`torch._disable_dynamo`: the first call imports `torch._dynamo`, 1.7 s of module code on this 2-core machine, which
sat on the learner's start-up path (36% of the 4.8 s from launch to the first update on FetchReach, measured with
the start-up trace described in docs/performance.md). `FusedAdam` calls the kernel itself: the same update, bit for
bit (tests/unit/test_adam.py), the same `state_dict` layout (checkpoints load either way), none of the import.

Where the kernel does not exist (an older torch, a device without it) `make_adam` returns `torch.optim.Adam`.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def fused_kernel_available(device: torch.device) -> bool:
    """torch >= 2.4 has the fused Adam kernel for CPU; CUDA has had it longer."""
    return hasattr(torch, "_fused_adam_") and device.type in ("cpu", "cuda")


class FusedAdam:
    """Plain Adam (no weight decay, no amsgrad), the update of `torch.optim.Adam(params, lr, fused=True)`."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("FusedAdam: no parameters")
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        # torch's fused Adam keeps each step count as a float32 tensor on the parameter's device
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]
        self._started = [False] * len(self.params)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        idx = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not idx:
            return
        steps = [self.steps[i] for i in idx]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            [self.params[i] for i in idx], [self.params[i].grad for i in idx], [self.exp_avg[i] for i in idx],
            [self.exp_avg_sq[i] for i in idx], [], steps, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
            weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False,
        )
        for i in idx:
            self._started[i] = True

    @property
    def state(self) -> dict:
        """torch.optim.Adam's `state`: parameter -> {"step", "exp_avg", "exp_avg_sq"}, the live tensors (writing into
        them changes the optimiser), for the parameters that have taken a step."""
        return {p: {"step": self.steps[i], "exp_avg": self.exp_avg[i], "exp_avg_sq": self.exp_avg_sq[i]}
                for i, p in enumerate(self.params) if self._started[i]}

    # ------------------------------------------------------------------ torch.optim.Adam's state_dict layout
    def _group(self) -> dict:
        return {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0, "amsgrad": False,
                "maximize": False, "foreach": None, "capturable": False, "differentiable": False, "fused": True,
                "decoupled_weight_decay": False, "params": list(range(len(self.params)))}

    def state_dict(self) -> dict:
        state = {i: {"step": self.steps[i].clone(), "exp_avg": self.exp_avg[i].clone(),
                     "exp_avg_sq": self.exp_avg_sq[i].clone()} for i in range(len(self.params)) if self._started[i]}
        return {"state": state, "param_groups": [self._group()]}

    def load_state_dict(self, d: dict) -> None:
        groups = d.get("param_groups") or []
        if len(groups) != 1 or len(groups[0].get("params", [])) != len(self.params):
            raise ValueError(f"FusedAdam: a state dict for {len(self.params)} parameters in one group was expected")
        g = groups[0]
        self.lr, self.betas, self.eps = float(g["lr"]), (float(g["betas"][0]), float(g["betas"][1])), float(g["eps"])
        ids = list(g["params"])
        state = d.get("state") or {}
        for i, p in enumerate(self.params):
            s = state.get(ids[i])
            if s is None:
                self.steps[i].zero_(), self.exp_avg[i].zero_(), self.exp_avg_sq[i].zero_()
                self._started[i] = False
                continue
            self.steps[i].copy_(torch.as_tensor(s["step"], dtype=torch.float32))
            self.exp_avg[i].copy_(s["exp_avg"].to(p.device, p.dtype))
            self.exp_avg_sq[i].copy_(s["exp_avg_sq"].to(p.device, p.dtype))
            self._started[i] = True


def make_adam(params: Iterable[torch.nn.Parameter], lr: float, device: torch.device):
    """FusedAdam where the kernel exists, else torch.optim.Adam (fused on CUDA, the default elsewhere)."""
    params = list(params)
    if fused_kernel_available(device):
        return FusedAdam(params, lr)
    return torch.optim.Adam(params, lr=lr, fused=device.type == "cuda" or None)


def learning_rate(opt) -> float:
    """The learning rate of an optimiser from `make_adam`."""
    return float(opt.lr) if isinstance(opt, FusedAdam) else float(opt.param_groups[0]["lr"])


def set_learning_rate(opt, lr: float) -> float:
    """Set the learning rate of an optimiser from `make_adam` (FusedAdam, or torch.optim.Adam's every group); returns
    the previous one."""
    if isinstance(opt, FusedAdam):
        old, opt.lr = opt.lr, float(lr)
        return old
    old = float(opt.param_groups[0]["lr"])
    for g in opt.param_groups:
        g["lr"] = float(lr)
    return old
