"""Helpers and fixtures shared by the numerics tests (test_numerics.py, test_numerics_steps.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnpg.model.exact import ExactEvaluator, uniform_J

M8 = "model.m=8"


# ------------------------------------------------------------------ helpers

def randn(rng: np.random.Generator, *shape: int) -> torch.Tensor:
    return torch.from_numpy(rng.standard_normal(shape))


def random_valid_actions(world, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """a uniform valid local action for every robot of every state (B, N)."""
    return (rng.random(states.shape) * world.n_actions[states]).astype(np.int64)


def perturbed_thetas(p, seed: int, sigma: float = 3.0) -> np.ndarray:
    """thetas (N, m, d) around the shared init, as the production code takes them (numpy)."""
    rng = np.random.default_rng(seed)
    return p.init.W0.numpy() + sigma * rng.standard_normal(p.init.W0.shape)


@pytest.fixture(scope="module")
def ev321(problem):
    p = problem("path-3-2-1", M8)
    return p, ExactEvaluator(p.world, p.feature_name, p.init)


@pytest.fixture(scope="module")
def ev11(problem):
    p = problem("path-1-1", M8)
    return p, ExactEvaluator(p.world, p.feature_name, p.init)


@pytest.fixture(scope="module")
def moving_thetas(ev321):
    """A clearly non-uniform 3-2-1 policy (J well above the uniform value): noise plus a push along grad J."""
    p, ev = ev321
    # onehot-centered moves the logits differences with the whole of theta_r (onehot: with its action part only),
    # so the same noise would saturate most policies; these scales leave about 3% of them above 0.999
    sigma, push = (0.3, 3.0) if p.feature_name == "onehot-centered" else (3.0, 50.0)
    th = perturbed_thetas(p, 2, sigma)
    _, g, _ = ev.J_and_grad(th)
    th = th + push * g / np.abs(g).max()
    assert ev.J(th) > uniform_J(p.world) + 0.02
    return th


