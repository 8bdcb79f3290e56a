"""The agent core's state: its row of the mixing matrix, the round's critic data, what it knows of the round."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dnpg.wire import protocol as pr

Row = list[tuple[int, float]]  # (j, a_ij(t)) in sorted j order, i itself included


@dataclass(frozen=True, slots=True)
class Mix:
    """Agent i's row of the mixing matrix A(t), as the critic kernel takes it."""
    row: Row                 # (j, a_ij(t)) in sorted j order, i included
    nbrs: tuple[int, ...]    # the j != i of the row, in its order
    weights: np.ndarray      # the a_ij(t) of the row
    own_pos: int             # where i sits in it


@dataclass
class Critic:
    """The round's critic data, fixed once its batch and reward are in (eqs. 28a-28c, 29)."""
    # per step t: (x_t (N, d) the features of z_t, x'_t those of z'_t, r_i(z_t) the agent's own reward, eta_{c,t},
    # the bootstrap factor of z'_t in the TD target (gamma), max_j ||x_j(z_t)|| (bounds the TD step's size))
    steps: list[tuple[np.ndarray, np.ndarray, float, float, float, float]]
    started: float           # when step 0 began (the caller's clock)
    acc: np.ndarray          # sum_t eta_{c,t} W_i(t): W_i,out's numerator (flat)
    eta_sum: float = 0.0
    td_abs: float = 0.0
    first_done: float | None = None  # when step 0 ended (its W_j(0) in: the round's start skew is behind)


@dataclass
class RoundState:
    """What agent i knows of round k; a new one at every RoundStart."""
    k: int
    isolated: frozenset[int]
    dead: frozenset[int]                  # agents out of this round (not live at its start, or died in it)
    dead0: frozenset[int] = frozenset()   # those not live at its start (``dead`` is this object until a death)
    end: int = 0                          # the step the round's critic ends at: T_c (a replay: where the run stopped)
    batch: pr.Batch | None = None
    prepared: list | None = None          # the critic's inputs from the batch (AgentCore._critic_inputs)
    reward: pr.Reward | None = None
    critic: Critic | None = None
    t: int = -1                           # critic step in progress (-1: not started, T_c: done)
    waiting_since: float = 0.0            # when step t began waiting for its W_j(t) (its deadline's start)
    missing: dict[int, frozenset[int]] = field(default_factory=dict)  # step -> neighbours given up on
    plain: list = field(default_factory=list)  # phase -> the Mix of a step with nobody dead or given up on
    mix_next: Mix | None = None           # the Mix of step t, as the critic step before it published W_i(t) with it
