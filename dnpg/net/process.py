"""What every role's process main does first: read the run directory, set up logging and the scheduling policy.

The mains themselves are in each role's ``shell.py`` (``dnpg agent``, ``dnpg envserver``, ``dnpg coordinator``).
Each reads the resolved scenario from RUN_DIR/config.toml and the run id from RUN_DIR/run.json (written by
``dnpg run`` or ``dnpg prepare``; on other hosts copy the run directory's config.toml and run.json), connects to
the router as a Zenoh client, runs its core through a :class:`~dnpg.net.node.Node` and always closes its session.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from dnpg.errors import UserError
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem


def setup_logging(role: str, ident) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role}-{ident} %(levelname)s %(message)s")


_PRELOADED: list[Problem] = []  # built by the template a child was forked from (dnpg.run.zygote)


def preload(problem: Problem) -> None:
    """Keep ``problem`` (its world, features, init and schedule computed) for the children forked from here."""
    _ = problem.world, problem.d, problem.init, problem.schedule
    _PRELOADED.append(problem)


def load_run(run_dir: Path, run: str | None) -> tuple[Problem, str]:
    from dnpg.threads import batch_scheduling
    batch_scheduling()  # every role's process (dnpg.threads), before its Zenoh session
    cfg = run_dir / "config.toml"
    if not cfg.is_file():
        raise UserError(f"{run_dir}: not a run directory (no config.toml)")
    scenario = load_scenario(cfg)
    # the template's Problem when it is this one: its pages stay shared
    problem = next((p for p in _PRELOADED if p.scenario == scenario), None) or Problem(scenario)
    if run is None:
        try:
            run = json.loads((run_dir / "run.json").read_text())["run"]
        except (OSError, ValueError, KeyError):
            raise UserError(f"{run_dir}: no run.json with the run id; pass --run") from None
    _ = problem.d, problem.schedule
    return problem, run


def lease_ms(problem: Problem) -> int:
    """Zenoh's lease: a frozen (SIGSTOP) process counts as dead after this long."""
    return int(problem.scenario.runtime.lease_s * 1000)
