"""Adam (Kingma & Ba), the update of ``torch.optim.Adam`` with its defaults, without ``torch.optim``.

``torch.optim`` optimisers import ``torch._dynamo`` (and sympy) the first time a process builds
or steps one: 1.5 s on this project's machines, paid by every ``sfl estimate`` and by the first
pair of every labelling worker, for an update of four lines. This is that update, for the
labeller's few parameter tensors; the test suite checks it against ``torch.optim.Adam``.

Per parameter p with gradient g, at step t (bias-corrected moments, no weight decay):

    m <- b1 m + (1 - b1) g          v <- b2 v + (1 - b2) g^2
    p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
"""

from __future__ import annotations

import math

import torch


class Adam:
    """Adam over parameter groups ``[{"params": [tensors], "lr": float}, ...]``.

    Like ``torch.optim.Adam``: ``param_groups`` (each group's ``"lr"`` may be changed between
    steps), ``zero_grad()``, ``step()``. betas, eps: the usual constants (torch's defaults).
    """

    def __init__(self, param_groups: list[dict], *, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.param_groups = [dict(g, params=list(g["params"])) for g in param_groups]
        for g in self.param_groups:
            if "lr" not in g or not g["params"]:
                raise ValueError("every parameter group needs params and an lr")
        self.betas, self.eps = betas, eps
        self.t = 0
        self._m = {id(p): torch.zeros_like(p) for g in self.param_groups for p in g["params"]}
        self._v = {id(p): torch.zeros_like(p) for g in self.param_groups for p in g["params"]}

    def zero_grad(self) -> None:
        """Forget every parameter's gradient (set it to None)."""
        for g in self.param_groups:
            for p in g["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on every parameter that has a gradient."""
        self.t += 1
        b1, b2 = self.betas
        bc1 = 1.0 - b1 ** self.t
        bc2_sqrt = math.sqrt(1.0 - b2 ** self.t)
        for g in self.param_groups:
            step_size = g["lr"] / bc1
            for p in g["params"]:
                if p.grad is None:
                    continue
                m, v = self._m[id(p)], self._v[id(p)]
                m.lerp_(p.grad, 1.0 - b1)
                v.mul_(b2).addcmul_(p.grad, p.grad, value=1.0 - b2)
                p.addcdiv_(m, v.sqrt().div_(bc2_sqrt).add_(self.eps), value=-step_size)
