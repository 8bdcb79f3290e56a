"""Environments behind the protocol of dnpg.model.env: the path network, the PettingZoo adapter (the door for any
discrete-action multi-agent env), the paper's world exported as a PettingZoo ParallelEnv, and the probe that writes
an env's spec (sizes, feature scaling) into the run's config.toml so that no agent ever imports the env's package.

Only the envserver (and ``dnpg sim``, which runs it in-process) builds an env; the adapter and the env's own
packages are imported inside :func:`make_env`, never at the top of a module an agent or the ``dnpg run`` template
loads (pyproject.toml's import contracts; ``dnpg.run.zygote`` checks the template).
"""
from __future__ import annotations

from dnpg.model.env import Env


def make_env(problem, lanes: int | None = None) -> Env:
    """The live env of a problem's scenario: the path network, or the PettingZoo env checked against its spec."""
    env = problem.scenario.env
    if env.kind == "path":
        from dnpg.envs.path import PathEnv
        return PathEnv(problem.world)
    from dnpg.envs.pettingzoo import PettingZooEnv
    return PettingZooEnv.for_problem(problem, lanes)
