"""Shared fixtures for the algorithm-core tests: cached problems and an independent dense evaluator."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch

# The core's tensors are tiny: intra-op threads only add wake-up latency (torch.log_softmax on a (5, 3)
# tensor takes ~7 ms with 2 threads on a busy 2-core machine, ~6 us with 1). dnpg sim/baseline do the same.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@lru_cache(maxsize=None)
def _problem(name: str, overrides: tuple[str, ...]):
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    return Problem(load_scenario(SCENARIOS / f"{name}.toml", list(overrides)))


@pytest.fixture(scope="session")
def problem():
    """problem("path-1-1", "model.m=8", ...) -> a cached dnpg.problem.Problem (world/tables built once)."""
    return lambda name, *overrides: _problem(name, tuple(overrides))


def dense_values(world, pi: np.ndarray) -> np.ndarray:
    """V^pi by a dense solve of (I - g P_pi) V = (1-g) r_pi built from world.tables; pi (N, S, A) local policies."""
    t = world.tables
    S, g = world.n_states, world.gamma
    ja = world.joint_actions  # (JA, N)
    prob = np.ones(t.next.shape)
    for i in range(world.n_agents):
        prob *= pi[i][:, ja[:, i]]  # (S, JA)
    prob = np.where(t.valid, prob, 0.0)
    P = np.zeros((S, S))
    np.add.at(P, (np.repeat(np.arange(S), ja.shape[0]), t.next.reshape(-1)), prob.reshape(-1))
    r = (prob * t.rbar).sum(1)
    return np.linalg.solve(np.eye(S) - g * P, (1 - g) * r), P


@pytest.fixture(scope="session")
def dense():
    """dense(world, pi) -> (V (S,), P_pi (S, S)): the textbook linear solve, independent of JointSolver."""
    return dense_values
