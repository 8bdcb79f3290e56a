"""The range checks of a Batch message, per env kind (pure functions of the world and the message): the agent's core
rejects, counts and logs a batch that fails them (``AgentCore.check_batch``), and never uses it."""
from __future__ import annotations

import numpy as np

from dnpg.wire import protocol as pr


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
