"""``dnpg agent --id I``: the agent's core behind a Zenoh node (its private reward, critic W_i, actor theta_i)."""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from dnpg.errors import UserError
from dnpg.net.process import _lease_ms, _profiler, load_run, setup_logging
from dnpg.net.security import client_auth
from dnpg.wire import protocol as pr

log = logging.getLogger("dnpg")


def agent_main(run_dir: Path, agent_id: int, connect: list[str], run: str | None = None,
               secret: Path | None = None) -> int:
    from agent.core import AgentCore
    from dnpg.net.node import Node
    from dnpg.store.checkpoint import Checkpoints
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
