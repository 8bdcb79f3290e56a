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


def agent_main(run_dir: Path, agent_id: int, connect: list[str], run: str | None = None) -> int:
    from agent.core import AgentCore
    from dnpg.node import Node
    problem, run = load_run(run_dir, run)
    if not 1 <= agent_id <= problem.n:
        raise UserError(f"unknown agent id {agent_id} (agents are 1..{problem.n})")
    setup_logging("agent", agent_id)
    core = AgentCore(problem, agent_id, run)
    timeout = problem.scenario.runtime.step_timeout_s
    node = Node(core, "agent", agent_id, connect, run)
    since = {"step": (core.round, core.t), "at": time.monotonic()}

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
            return core.give_up(core.t, waiting)
        return []

    try:
        node.announce()
        prof = _profiler()
        node.loop_inline(core.handle, tick, interval=0.1)  # tick only checks the step deadline (seconds)
        if prof is not None:
            prof.disable()
            prof.dump_stats(f"{os.environ['DNPG_PROFILE']}.agent-{agent_id}")
        cpu = os.times()
        log.info("stopped (%s) after round %d; W sent %d, received %d; cpu user %.2f s sys %.2f s", node.stopped_by,
                 core.round, core.stats["W_sent"], core.stats["W_received"], cpu.user, cpu.system)
    finally:
        node.close()
    return 0


def envserver_main(run_dir: Path, connect: list[str], run: str | None = None) -> int:
    from dnpg.node import Node
    from envserver.core import EnvCore
    problem, run = load_run(run_dir, run)
    setup_logging("envserver", 0)
    core = EnvCore(problem, run)
    node = Node(core, "env", 0, connect, run)
    try:
        node.announce()
        node.loop(core.handle)
        log.info("stopped (%s)", node.stopped_by)
    finally:
        node.close()
    return 0


def coordinator_main(run_dir: Path, connect: list[str], run: str | None = None) -> int:
    from coordinator.core import CoordCore
    from coordinator.summary import build_summary
    from dnpg.node import Node
    from dnpg.rundir import RunDir
    problem, run = load_run(run_dir, run)
    setup_logging("coordinator", 0)
    sc = problem.scenario
    rd = RunDir(run_dir)
    (run_dir / "metrics.jsonl").write_text("")
    core = CoordCore(problem, run)
    node = Node(core, "coord", 0, connect, run)
    alive: set[str] = set()
    lost: list[str] = []
    want = {"env/0"} | {f"agent/{i}" for i in range(1, problem.n + 1)}
    root = pr.Keys(run).alive_prefix

    def on_put(key: str) -> None:
        alive.add(key.removeprefix(root))

    def on_delete(key: str) -> None:
        name = key.removeprefix(root)
        alive.discard(name)
        if name in want and not core.finished:
            lost.append(name)

    try:
        node.announce()
        node.shell.watch_liveliness(f"{root}**", on_put, on_delete)
        t_wait = time.monotonic()
        while not want <= alive:
            if node.shell.stop.is_set():
                return 130
            if time.monotonic() - t_wait > sc.runtime.start_timeout_s:
                missing = sorted(want - alive)
                log.error("not announced within %.0f s: %s", sc.runtime.start_timeout_s, ", ".join(missing))
                return EXIT_PEER_LOST
            time.sleep(0.01)
        t0 = time.monotonic()
        node.publish(core.start(0.0))
        last_progress = time.monotonic()
        final: list = []
        while not core.finished and not node.shell.stop.is_set():
            if lost:
                log.error("%s disappeared (liveliness token gone) during round %d; stopping the run",
                          ", ".join(lost), core.round)
                node.publish([core._out(core.keys.stop, pr.Stop, round=max(core.round, 0), reason="peer lost")])
                return EXIT_PEER_LOST
            msg = node.receive(0.05)
            if msg is not None:
                outs = core.handle(msg, time.monotonic() - t0)
                final += [o for o in outs if isinstance(o.msg, pr.Stop)]  # sent once summary.json is written
                node.publish([o for o in outs if not isinstance(o.msg, pr.Stop)])
                rows = core.drain_rows()
                if rows:
                    rd.append_rows(rows)
                    last_progress = time.monotonic()
            if time.monotonic() - last_progress > sc.runtime.round_timeout_s:
                log.error("round %d stalled: nothing completed within %.0f s", core.round, sc.runtime.round_timeout_s)
                return EXIT_STALLED
        if not core.finished:
            return 130
        summary = build_summary(problem, mode="distributed", run=run, rounds=sc.train.rounds,
                                J_initial=core.J_initial, J_final=core.J_final, wall_s=time.monotonic() - t0,
                                digests=core.last_digests, extra={"rejected": dict(node.rejected)},
                                J_half_width=core.J_half_width)
        rd.write_json("summary.json", summary)
        node.publish(final)
        log.info("finished %d rounds in %.1f s", sc.train.rounds, summary["wall_s"])
        return 0
    finally:
        node.close()

