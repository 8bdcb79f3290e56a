"""The process mains: ``dnpg agent``, ``dnpg envserver``, ``dnpg coordinator``.

Each reads the resolved scenario from RUN_DIR/config.toml and the run id from RUN_DIR/run.json
(written by ``dnpg run``; on other hosts copy the run directory's config.toml and run.json),
connects to the router as a Zenoh client, runs its core through a :class:`~dnpg.node.Node`
and always closes its session.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path

from dnpg import protocol as pr
from dnpg.config import load_scenario
from dnpg.errors import UserError
from dnpg.problem import Problem
from dnpg.security import client_auth

log = logging.getLogger("dnpg")

EXIT_PEER_LOST = 3
EXIT_STALLED = 4


def setup_logging(role: str, ident) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role}-{ident} %(levelname)s %(message)s")


def load_run(run_dir: Path, run: str | None) -> tuple[Problem, str]:
    from dnpg.threads import single_thread_torch
    single_thread_torch()  # before any torch work (the Problem's init, the cores)
    cfg = run_dir / "config.toml"
    if not cfg.is_file():
        raise UserError(f"{run_dir}: not a run directory (no config.toml)")
    problem = Problem(load_scenario(cfg))
    if run is None:
        try:
            run = json.loads((run_dir / "run.json").read_text())["run"]
        except (OSError, ValueError, KeyError):
            raise UserError(f"{run_dir}: no run.json with the run id; pass --run") from None
    _ = problem.d, problem.schedule
    return problem, run


def _profiler():
    """DNPG_PROFILE=PATH: profile the main loop with cProfile into PATH.<role>-<id> (development aid)."""
    if not os.environ.get("DNPG_PROFILE"):
        return None
    import cProfile
    prof = cProfile.Profile()
    prof.enable()
    return prof


def _lease_ms(problem: Problem) -> int:
    return int(problem.scenario.runtime.lease_s * 1000)


def agent_main(run_dir: Path, agent_id: int, connect: list[str], run: str | None = None,
               secret: Path | None = None) -> int:
    from agent.core import AgentCore
    from dnpg.checkpoint import Checkpoints
    from dnpg.node import Node
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)  # a missing or unreadable secret file: one line, exit 2, before anything else
    if not 1 <= agent_id <= problem.n:
        raise UserError(f"unknown agent id {agent_id} (agents are 1..{problem.n})")
    setup_logging("agent", agent_id)
    core = AgentCore(problem, agent_id, run)
    ckpt = Checkpoints(run_dir, run, f"agent-{agent_id}")
    state = ckpt.load()
    if state is not None:
        core.restore(state)
        log.info("resumed from checkpoint of round %d; rejoining at the next round boundary", core.round)
    timeout = problem.scenario.runtime.step_timeout_s
    # a Resend republishes the last period + 1 W_i(t): the one a stuck neighbour waits for is among them
    w_keep = min(problem.schedule.period, problem.scenario.critic.T_c) + 1
    node = Node(core, "agent", agent_id, connect, run, lease_ms=_lease_ms(problem), extra_json5=auth, replay=True,
                w_keep=w_keep)
    since = {"step": (core.round, core.t), "at": time.monotonic()}

    def handle_outs(outs: list) -> list:
        if any(isinstance(o.msg, pr.Report) for o in outs):  # the round is done: checkpoint, then report
            ckpt.write(core.checkpoint())
        return outs

    def handle(msg) -> list:
        return handle_outs(core.handle(msg))

    def tick() -> list:
        now, step = time.monotonic(), (core.round, core.t)
        if step != since["step"]:
            since.update(step=step, at=now)
            return []
        waiting = core.waiting_for()
        if waiting and now - since["at"] > timeout:
            log.warning("round %d step %d: no W from %s within %.1f s; mixing without them",
                        core.round, core.t, sorted(waiting), timeout)
            since["at"] = now
            return handle_outs(core.give_up(core.t, waiting))
        return []

    try:
        node.announce()
        prof = _profiler()
        node.loop_inline(handle, tick, interval=0.1)  # tick only checks the step deadline (seconds)
        if prof is not None:
            prof.disable()
            prof.dump_stats(f"{os.environ['DNPG_PROFILE']}.agent-{agent_id}")
        cpu = os.times()
        log.info("stopped (%s) after round %d; W sent %d, received %d, mixed %d; cpu user %.2f s sys %.2f s",
                 node.stopped_by, core.round, core.stats["W_sent"], core.stats["W_received"], core.stats["W_mixed"],
                 cpu.user, cpu.system)
    finally:
        node.close()
    return 0


def envserver_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    from dnpg.checkpoint import Checkpoints
    from dnpg.node import Node
    from envserver.core import EnvCore
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("envserver", 0)
    core = EnvCore(problem, run)
    ckpt = Checkpoints(run_dir, run, "envserver")
    node = Node(core, "env", 0, connect, run, lease_ms=_lease_ms(problem), extra_json5=auth, replay=True)
    state = ckpt.load()
    if state is not None:
        core.restore(state["core"])
        node.replay = [(k, key, bytes(p)) for k, key, p in state["replay"]]
        log.info("resumed from checkpoint (rounds evaluated up to %d)", max(core.evaluated, default=-1))

    def handle(msg) -> list:
        outs = core.handle(msg)
        if any(isinstance(o.msg, (pr.Batch, pr.Eval)) for o in outs):
            node.publish(outs)  # published first (the replay buffer then holds them), then checkpointed
            ckpt.write({"core": core.checkpoint(), "replay": node.replay})
            return []
        return outs

    try:
        node.announce()
        node.loop(handle)
        log.info("stopped (%s)", node.stopped_by)
    finally:
        node.close()
    return 0


def coordinator_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    from coordinator.liveness import CoordinatorShell
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("coordinator", 0)
    return CoordinatorShell(problem, run, run_dir, connect, _lease_ms(problem), auth).main()
