"""The two-layer ReLU critic and actor of Section IV-A: their shared initialisation and the projection set S_B^W as
a receiver checks it. numpy float64; the networks' computations are the compiled kernels of dnpg.kernels, their
specification in torch is tests/reference.py.

Shapes: a critic parameter W_i is (N, m, d) — block j (rows (j-1)m+1..jm of the paper) reads
x_j. An actor parameter theta_i is (m, d). Signs b are (N, m), b[i-1] are actor i's signs.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Init:
    """Shared initialisation: fixed signs b_r ~ Unif{-1,+1} and W'(0)_r ~ N(0, I_d/d). numpy arrays; the torch
    views (``b``, ``W0``, ``sb``, ``theta0``) are for the specification and the tests: torch is imported only there."""

    b_np: np.ndarray  # (N, m)
    W0_np: np.ndarray  # (N, m, d)
    scale: float  # (mN)^-p
    radius: float  # B / sqrt(N)

    def __post_init__(self) -> None:
        # the kernels' layouts (dnpg.kernels): W(0) flat, the critic's fixed output weights (mN)^-p b_r flat
        object.__setattr__(self, "sb_np", self.scale * self.b_np)
        object.__setattr__(self, "W0_flat", self.W0_np.reshape(-1))
        object.__setattr__(self, "sb_flat", self.sb_np.reshape(-1))

    @property
    def n_agents(self) -> int:
        return self.W0_np.shape[0]

    def theta0_np(self, i: int) -> np.ndarray:
        """theta_i(0) = block i of W'(0) (agents 1..N), a copy."""
        return self.W0_np[i - 1].copy()

    # ---- torch views of the same memory (the specification, tests/reference.py) ----------------------------------
    @cached_property
    def W0(self):
        import torch
        return torch.from_numpy(self.W0_np)

    @cached_property
    def b(self):
        import torch
        return torch.from_numpy(self.b_np)

    @cached_property
    def sb(self):
        import torch
        return torch.from_numpy(self.sb_np)

    def theta0(self, i: int):
        """theta_i(0) as a torch tensor (a copy)."""
        return self.W0[i - 1].clone()


def shared_init(n: int, m: int, d: int, p: float, B: float, rng: np.random.Generator) -> Init:
    """Algorithm 1, Initialization: W_i(0) = W'(0), theta_j(0) = block j of W'(0)."""
    from dnpg.kernels.mathlib import power  # the kernels load numba: only once a problem is initialised
    b = rng.choice(np.array([-1.0, 1.0]), size=(n, m))
    W0 = rng.standard_normal((n, m, d)) / np.sqrt(d)
    scale = power(float(m * n), -p)  # (mN)^-p with dnpg's own exp and log: the same bits on every CPU
    return Init(b_np=b, W0_np=W0, scale=scale, radius=float(B / np.sqrt(n)))


# ---- the projection sets as seen by a receiver: distance of a flat float64 W from W(0) -----------
def ball_distance(data, init: Init) -> float:
    """max over blocks j of ||W_j - W(0)_j|| for a W's float64 bytes (inf or NaN for non-finite values)."""
    from dnpg.kernels import critic as critic_kernels
    return critic_kernels.ball_distance(np.frombuffer(data, "<f8"), init.W0_flat, init.n_agents)


def in_critic_ball(data, init: Init) -> bool:
    """Every block of W within B/sqrt(N) of W(0), as the projection S_B^W leaves it (1e-9 relative slack)."""
    return ball_distance(data, init) <= init.radius * (1 + 1e-9)


def digest(x) -> str:
    """sha256 of an array's (or a torch tensor's) float64 bytes (C order)."""
    arr = x.detach().numpy() if hasattr(x, "detach") else x
    return hashlib.sha256(np.ascontiguousarray(arr, dtype="<f8").tobytes()).hexdigest()
