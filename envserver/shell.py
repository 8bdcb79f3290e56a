"""``dnpg envserver``: the envserver's core behind a Zenoh node (the world, samplers, evaluation, private rewards)."""
from __future__ import annotations

import logging
from pathlib import Path

from dnpg.net.process import _lease_ms, load_run, setup_logging
from dnpg.net.security import client_auth
from dnpg.wire import protocol as pr

log = logging.getLogger("dnpg")


def envserver_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    from dnpg.store.checkpoint import Checkpoints
    from dnpg.net.node import Node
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
