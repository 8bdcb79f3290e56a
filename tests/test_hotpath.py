"""The critic step's hot path gives exactly the bits of the paper-named reference functions."""
from __future__ import annotations

import numpy as np
import torch

from agent import steps
from tests import reference as ref
from dnpg.model import networks as nw
from dnpg.wire import protocol as pr
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem


def test_critic_workspace_is_bitwise_critic_step():
    """CriticStep.step == ref.critic_step bit for bit (W_i(t+1) and delta), inside and outside the
    projection radius, ring and matching rows, over chained steps that reuse its buffers."""
    init = Problem(load_scenario("scenarios/path-3-2-1.toml")).init
    ws = steps.CriticStep(init)
    g = torch.Generator().manual_seed(0)
    randn = lambda *shape: torch.randn(shape, generator=g, dtype=torch.float64)  # noqa: E731
    projected = kept = 0
    W = init.W0.clone()
    with torch.inference_mode():
        for it in range(600):
            scale = (0.0, 0.01, 1.0, 30.0)[it % 4]
            Ws = {1: W, 2: W + scale * randn(*W.shape), 6: W + scale * randn(*W.shape)}
            row = [(1, 1 / 3), (2, 1 / 3), (6, 1 / 3)] if it % 2 else [(1, 0.5), (2, 0.5)]
            xx = randn(6, init.W0.shape[2], 2).contiguous()
            r, eta = float(randn(1)), (1.0, 0.01, 50.0)[it % 3]
            want, d_want = ref.critic_step(row, Ws, 1, xx, r, eta, 0.9, init)
            got, d_got = ws.step(row, [Ws[j] for j, _ in row], W, xx, xx[:, None, :, 0], r, eta, 0.9)
            assert d_got == d_want
            assert got.numpy().tobytes() == want.numpy().tobytes()
            if got is ws.mix[0] or got is ws.mix[1]:
                kept += 1
            else:
                projected += 1
            W = got if it % 2 else init.W0 + 0.001 * randn(*W.shape)
    assert projected > 50 and kept > 50  # both branches of the projection were exercised



def test_projection_bound_skips_only_tests_that_cannot_project():
    """With the neighbours' distances and max ||x_j|| given, CriticStep.step skips the projection test
    whenever the bound proves it unnecessary, and still returns critic_step's bits, on a chain of steps that
    drifts from the initialisation to the sphere and gets projected there."""
    init = Problem(load_scenario("scenarios/path-3-2-1.toml")).init
    ws = steps.CriticStep(init)
    g = torch.Generator().manual_seed(1)
    randn = lambda *shape: torch.randn(shape, generator=g, dtype=torch.float64)  # noqa: E731
    dist = lambda W: float((W - init.W0).square().sum((1, 2)).sqrt().max())  # noqa: E731
    W, projected, n, early = init.W0.clone(), 0, 900, None
    with torch.inference_mode():
        for it in range(n):
            if it == n // 2:
                early = ws.tests
            nb = nw.project_blocks(W + (0.02 if it < n // 2 else 3.0) * randn(*W.shape), init).clone()  # in S_B^W
            row = [(1, 0.5), (2, 0.5)]
            xx = randn(6, init.W0.shape[2], 2)
            xx = (xx / xx.norm(dim=1, keepdim=True)).contiguous()  # unit-norm x_j
            r, eta = float(randn(1)), (5.0 if it < n // 2 else 500.0)
            want, d_want = ref.critic_step(row, {1: W, 2: nb}, 1, xx, r, eta, 0.9, init)
            got, d_got = ws.step(row, [W, nb], W, xx, xx[:, None, :, 0], r, eta, 0.9, dist(nb), 1.0)
            assert d_got == d_want and got.numpy().tobytes() == want.numpy().tobytes()
            assert ws.dist >= dist(got) * (1 - 1e-12)  # the bound holds
            projected += not (got is ws.mix[0] or got is ws.mix[1])
            W = got
    assert early <= 5 and ws.tests > 100 and projected > 10  # skipped far inside; made (and projecting) near the sphere

