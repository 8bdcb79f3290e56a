"""The checks of a Batch and a Reward message (pure functions of the problem, the message and what the agent has
of its round), the batch's range checks per env kind: the agent's core rejects, counts and logs a message that fails
them (``AgentCore.check_batch``, ``check_reward``), and never uses it."""
from __future__ import annotations

import numpy as np

from dnpg.wire import protocol as pr


def batch(p, msg: pr.Batch, k: int, have: bool, path: bool) -> str | None:
    """Agent's check of Batch(k) (``have``: it has the round's batch already)."""
    n, T_c, world, B = p.n, p.scenario.critic.T_c, p.world, p.scenario.actor.batch
    D, A = world.state_dim, world.a_max
    want = {"s": ([T_c, D], "<f8"), "a": ([T_c, n], "<i8"), "s2": ([T_c, D], "<f8"), "a2": ([T_c, n], "<i8"),
            "done": ([T_c], "<i8"), "bs": ([B, D], "<f8"), "ba": ([B, n], "<i8"), "bm": ([B, n, A], "<i8")}
    if any(getattr(msg, f).shape != shp or getattr(msg, f).dtype != dt for f, (shp, dt) in want.items()):
        return "shape"
    if msg.round != k:
        return "window"
    if have:
        return "duplicate"
    done, bm = msg.done.numpy(), msg.bm.numpy()
    if not (np.isin(done, (0, 1)).all() and np.isin(bm, (0, 1)).all() and bm.any(-1).all()):
        return "range"  # flags are 0 or 1; every agent may take some action
    if any(not np.isfinite(getattr(msg, f).numpy()).all() for f in ("s", "s2", "bs")):
        return "nonfinite"  # a Tensor from the wire is checked already; this is the in-memory bus's check
    return path_batch(world, msg, done, bm) if path else vector_batch(world, msg, bm)


def reward(p, msg: pr.Reward, i: int, k: int, have: bool, path: bool) -> str | None:
    """Agent i's check of its Reward(k) (``have``: it has the round's reward already)."""
    if msg.r.shape != [p.scenario.critic.T_c] or msg.r.dtype != "<f8":
        return "shape"
    if msg.agent != i:
        return "sender"
    if msg.round != k:
        return "window"
    if have:
        return "duplicate"
    r = msg.r.numpy()
    if not np.isfinite(r).all():
        return "nonfinite"
    if path:
        c = p.scenario.env
        if r.size and (r.max() > 0.0 or r.min() < -(c.r_cost + c.r_collision)):
            return "range"  # r_i is 0, -r_cost or -r_cost - (p/N) r_collision
    return None


def path_batch(world, msg: pr.Batch, done: np.ndarray, bm: np.ndarray) -> str | None:
    """The path network: node indices, integral and in range, where the robot can be; valid actions; its episodes
    never end; the masks are the network's."""
    n = world.n_agents
    if done.any():
        return "range"
    for sf, af in (("s", "a"), ("s2", "a2"), ("bs", "ba")):
        sv, ac = getattr(msg, sf).numpy(), getattr(msg, af).numpy()
        if sv.min() < 0 or sv.max() >= world.n_nodes or (sv != np.floor(sv)).any():
            return "range"
        st = sv.astype(np.int64)
        if ac.min() < 0 or (ac >= world.n_actions[st]).any():
            return "range"
        if not world.reachable_mask[np.arange(n), st].all():
            return "range"  # a robot where it can never be (no draw of the samplers puts it there)
        if sf == "bs" and not np.array_equal(bm.astype(bool), world.valid(st)):
            return "range"
    return None


def vector_batch(world, msg: pr.Batch, bm: np.ndarray) -> str | None:
    """Any other env (dnpg.model.env.VectorWorld): every action below its agent's action count, the actor batch's
    allowed by its mask, masks only for actions the agent has."""
    for af in ("a", "a2", "ba"):
        ac = getattr(msg, af).numpy()
        if ac.min() < 0 or (ac >= world.n_actions_agent).any():
            return "range"
    if (bm.astype(bool) & ~world.action_range()).any():
        return "range"  # a mask allows an action the agent does not have
    if not np.take_along_axis(bm, msg.ba.numpy()[..., None], -1).all():
        return "range"  # an action its mask forbids
    return None
