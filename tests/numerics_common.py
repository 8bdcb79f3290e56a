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


def path_batch(run: str, world, s, a, s2=None, a2=None, bs=None, ba=None, round: int = 0, done=None, bm=None):
    """A Batch message of a path network (states: node indices (T, N), sent as float64 vectors); the parts not given
    repeat ``s`` / ``a``; ``done`` all 0, ``bm`` the network's masks of ``bs`` unless given."""
    from dnpg.wire import protocol as pr
    T = pr.Tensor.of
    s2 = s if s2 is None else s2
    a2 = a if a2 is None else a2
    bs = s if bs is None else bs
    ba = a if ba is None else ba
    bm = np.asarray(world.valid(np.clip(bs, 0, world.n_nodes - 1))) if bm is None else bm
    done = np.zeros(len(s), dtype=np.int64) if done is None else done
    f = lambda x: T(np.asarray(x, dtype=np.float64))  # noqa: E731
    i = lambda x: T(np.asarray(x, dtype=np.int64))  # noqa: E731
    return pr.Batch(run=run, sender="env", round=round, s=f(s), a=i(a), s2=f(s2), a2=i(a2), done=i(done), bs=f(bs),
                    ba=i(ba), bm=i(bm))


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


