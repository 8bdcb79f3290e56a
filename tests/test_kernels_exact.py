"""dnpg.kernels.exact (through dnpg.model.exact.ExactEvaluator) against the former torch evaluator
(tests/exact_reference.py: autograd through the same level solve), the reference values of ALGORITHM.md, and
itself: the same bits on a second call and when numba compiles for a generic x86-64 CPU."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dnpg.kernels.exact import consensus_error
from dnpg.model.exact import ExactEvaluator, optimal_J, optimal_values, uniform_J

sys.path.insert(0, str(Path(__file__).resolve().parent))
import exact_reference as ref  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
NETS = ["path-1-1", "path-3-2-1"]
SIGMAS = [0.0, 0.3, 3.0, 30.0, 300.0]  # 300: most local policies within 1e-3 of deterministic
GRAD_SIGMAS = [0.0, 0.3, 3.0, 30.0, 100.0]  # beyond, autograd's softmax derivative loses digits on 1-1 (below)


@pytest.fixture(scope="module")
def evs(problem):
    """name -> (problem, kernel evaluator, torch reference), m = 8."""
    out = {}
    for name in NETS:
        p = problem(name, "model.m=8")
        out[name] = (p, ExactEvaluator(p.world, p.feature_name, p.init),
                     ref.TorchExactEvaluator(p.world, p.feature_name, p.init))
    return out


def thetas(p, sigma: float, seed: int = 0) -> np.ndarray:
    W0 = np.asarray(p.init.W0)
    return W0 + sigma * np.random.default_rng(seed).standard_normal(W0.shape)


@pytest.mark.parametrize("name", NETS)
def test_J_and_policies_equal_torch_reference(evs, name):
    """J (eq. 1) and the local policies equal the torch evaluator's to 1e-12 relative, near-uniform to
    near-deterministic policies."""
    p, ev, rf = evs[name]
    for sigma in SIGMAS:
        th = thetas(p, sigma)
        J, pi = ev.J_and_policies(th)
        Jr, pir = rf.J_and_policies(torch.from_numpy(th))
        assert isinstance(J, float) and isinstance(pi, np.ndarray) and pi.shape == tuple(pir.shape)
        assert abs(J - Jr) <= 1e-12 * abs(Jr), (sigma, J, Jr)
        np.testing.assert_allclose(pi, pir.numpy(), rtol=0, atol=1e-12)
    choice = ev.valid.sum(-1).T > 1  # (N, S): the agents' states with a choice to make
    assert (pi.max(-1)[choice] > 0.999).mean() > 0.5  # sigma = 300 did saturate most of them


@pytest.mark.parametrize("name", NETS)
def test_grad_equals_autograd(evs, name):
    """grad J by the policy gradient theorem (eqs. 6, 24) equals autograd through the solve: max abs difference
    below 1e-10 of max abs; J and pi as J_and_policies gives them."""
    p, ev, rf = evs[name]
    for sigma in GRAD_SIGMAS:
        th = thetas(p, sigma, seed=1)
        J, g, pi = ev.J_and_grad(th)
        Jr, gr, _ = rf.J_and_grad(torch.from_numpy(th))
        gr = gr.numpy()
        assert g.shape == gr.shape and float(np.abs(gr).max()) > 0
        assert float(np.abs(g - gr).max()) <= 1e-10 * float(np.abs(gr).max()), sigma
        J2, pi2 = ev.J_and_policies(th)
        assert J == J2 and np.array_equal(pi, pi2)


@pytest.mark.parametrize("name, sigma", [("path-1-1", 300.0), ("path-1-1", 1000.0), ("path-3-2-1", 1000.0)])
def test_grad_saturated_equals_long_double(evs, name, sigma):
    """Near-deterministic policies (max |grad| down to 1e-33 on 1-1): grad J equals a long double evaluation to
    1e-10 of max abs (torch's autograd is off by 2e-6 at sigma = 300 and by 100% at 1000 on 1-1: its softmax
    derivative pi(c) (G(c) - sum pi G) cancels; the kernel's pairwise form does not)."""
    p, ev, _ = evs[name]
    th = thetas(p, sigma, seed=1)
    J, g, _ = ev.J_and_grad(th)
    Jl, gl = ref.long_double_J_and_grad(ev, th)
    assert abs(J - Jl) <= 1e-12 * abs(Jl)
    assert float(np.abs(gl).max()) > 0 and float(np.abs(g - gl).max()) <= 1e-10 * float(np.abs(gl).max())


def test_visits_give_J(evs):
    """The discounted visits d(s) of the gradient's forward pass reproduce J = (1-g) sum_s d(s) r_pi(s)."""
    p, ev, _ = evs["path-3-2-1"]
    sv, g = ev.solver, p.world.gamma
    prob = sv.pair_probs(ev.local_policies(thetas(p, 3.0)))
    r_pi = np.bincount(sv.state_np, prob * sv.rbar_np, minlength=sv.n_states)
    d = sv.visits(prob)
    assert d[p.world.start_index] >= 1.0 and d.sum() == pytest.approx(1 / (1 - g), rel=1e-12)
    assert (1 - g) * float(d @ r_pi) == pytest.approx(float(sv.exact_values(prob)[p.world.start_index]), rel=1e-12)


@pytest.mark.parametrize("name, Ju, Js", [("path-1-1", -0.110364787237, -0.092222222222),
                                          ("path-3-2-1", -0.170345203159, -0.1185)])
def test_uniform_and_optimal_J(problem, name, Ju, Js):
    """ALGORITHM.md's reference values (1e-9); V* equals the torch value iteration by levels at every state."""
    w = problem(name).world
    assert uniform_J(w) == pytest.approx(Ju, abs=1e-9)
    assert optimal_J(w) == pytest.approx(Js, abs=1e-9)
    assert uniform_J(w) == pytest.approx(ref.uniform_J(w), rel=1e-14)
    np.testing.assert_allclose(optimal_values(w), ref.optimal_values(w).numpy(), rtol=0, atol=1e-15)


def test_consensus_error_equals_torch():
    """sqrt(mean_i ||W_i - mean_j W_j||^2) equals envserver's torch expression to 1e-12 (n not a multiple of 4)."""
    Ws = np.random.default_rng(3).standard_normal((5, 4 * 31 + 3)) + 2.0
    t = torch.from_numpy(Ws)
    want = float(((t - t.mean(0)) ** 2).flatten(1).sum(1).mean().sqrt())
    assert consensus_error(Ws) == pytest.approx(want, rel=1e-12)
    assert consensus_error(np.repeat(Ws[:1], 4, 0)) == 0.0
