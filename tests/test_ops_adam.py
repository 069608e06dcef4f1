"""The project's Adam against torch.optim.Adam (the oracle) on a small problem."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from sfl_core.ops.adam import Adam


def _problem(seed: int):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(3, generator=g, requires_grad=True)
    b = torch.randn(2, 4, generator=g, requires_grad=True)
    target = torch.randn(4, generator=g)
    return a, b, target


def _loss(a, b, target):
    return ((b.sum(0) - target) ** 2).sum() + (a ** 4).sum() - a.prod()


@pytest.mark.parametrize("fused", [False, True])
def test_adam_follows_torch_optim_adam_with_per_group_learning_rates(fused):
    ours_a, ours_b, target = _problem(0)
    ref_a, ref_b, _ = _problem(0)
    ours = Adam([{"params": [ours_a], "lr": 0.05}, {"params": [ours_b], "lr": 0.01}])
    ref = torch.optim.Adam([{"params": [ref_a], "lr": 0.05}, {"params": [ref_b], "lr": 0.01}], fused=fused)
    for step in range(60):
        for opt, (a, b) in ((ours, (ours_a, ours_b)), (ref, (ref_a, ref_b))):
            for group in opt.param_groups:  # a decaying schedule, as the labeller's
                group["lr"] = group["lr"] * 0.99
            opt.zero_grad()
            _loss(a, b, target).backward()
            opt.step()
    torch.testing.assert_close(ours_a, ref_a, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours_b, ref_b, rtol=1e-5, atol=1e-6)
    assert float(_loss(ours_a, ours_b, target)) < float(_loss(*_problem(0)))


def test_a_parameter_without_gradient_is_left_alone_and_groups_need_an_lr():
    a = torch.ones(2, requires_grad=True)
    idle = torch.ones(2, requires_grad=True)
    opt = Adam([{"params": [a, idle], "lr": 0.1}])
    (a ** 2).sum().backward()
    opt.step()
    assert torch.equal(idle.detach(), torch.ones(2)) and not torch.equal(a.detach(), torch.ones(2))
    with pytest.raises(ValueError, match="needs params and an lr"):
        Adam([{"params": [a]}])


def test_fitting_imports_no_torch_dynamo():
    code = ("import sys, numpy as np\n"
            "from sfl_core.pipeline import estimate\n"
            "from sfl_core.synthetic import simulate_pair\n"
            "estimate(simulate_pair('tiny', seed=0).pair, 'fast')\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
