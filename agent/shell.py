"""``dnpg agent --id I``: the agent's core behind a Zenoh node (its private reward, critic W_i, actor theta_i)."""
from __future__ import annotations

import logging
import os
from pathlib import Path

from agent.core import AgentCore
from dnpg.errors import UserError
from dnpg.net.node import Node
from dnpg.net.process import lease_ms, load_run, setup_logging
from dnpg.net.security import client_auth
from dnpg.store.checkpoint import Checkpoints
from dnpg.wire import protocol as pr
from dnpg.wire.machine import Checkpoint

log = logging.getLogger("dnpg")


def agent_main(run_dir: Path, agent_id: int, connect: list[str], run: str | None = None,
               secret: Path | None = None) -> int:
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
    # a Resend republishes the last period + 1 W_i(t): the one a stuck neighbour waits for is among them
    w_keep = min(problem.schedule.period, problem.scenario.critic.T_c) + 1
    node = Node(core, connect, run, max_bytes=pr.message_cap(problem), lease_ms=lease_ms(problem),
                extra_json5=auth, on={Checkpoint: lambda ins: ckpt.write(ins.state)}, resend=True, w_keep=w_keep,
                w_log=list(problem.init.W0_np.shape))
    try:
        done = node.serve()
        cpu = os.times()
        log.info("stopped (%s) after round %d; W sent %d, received %d, mixed %d, logged %d (in %d wlog messages); "
                 "cpu user %.2f s sys %.2f s", done.reason if done else "signal", core.round, core.stats["W_sent"],
                 core.stats["W_received"], core.stats["W_mixed"], node.wlog.entries, node.wlog.sent, cpu.user,
                 cpu.system)
    finally:
        node.close()
    return 0
