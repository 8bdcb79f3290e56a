"""``dnpg envserver``: the envserver's core behind a Zenoh node (the world, samplers, evaluation, private rewards)."""
from __future__ import annotations

import logging
from pathlib import Path

from dnpg.errors import UserError
from dnpg.net.node import Node
from dnpg.net.process import lease_ms, load_run, setup_logging
from dnpg.net.security import client_auth
from dnpg.store.checkpoint import Checkpoints
from dnpg.wire import protocol as pr
from dnpg.wire.machine import Checkpoint
from envserver.core import EnvCore

log = logging.getLogger("dnpg")


def envserver_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("envserver", 0)
    core = EnvCore(problem, run)
    ckpt = Checkpoints(run_dir, run, "envserver")
    # the checkpoint holds what it publishes (its resend buffer), written before it is put (write-ahead): a restarted
    # envserver resends what a Resend asks for even when it died between its checkpoint and its put
    node = Node(core, connect, run, max_bytes=pr.message_cap(problem), lease_ms=lease_ms(problem), extra_json5=auth,
                on={Checkpoint: lambda ins: ckpt.write({"core": ins.state, "sent": node.sent})}, resend=True,
                write_ahead=True)
    state = ckpt.load()
    if state is not None:
        core.restore(state["core"])
        node.sent = [(k, key, bytes(p)) for k, key, p in state.get("sent", [])]
        log.info("resumed from checkpoint (rounds evaluated up to %d)", max(core.evaluated, default=-1))
    try:
        done = node.serve(first=core.resume())  # a deferred evaluation the checkpoint still owes
        log.info("stopped (%s)", done.reason if done else "signal")
    finally:
        node.close()
    if done is not None and done.code:  # the env failed: one line, exit 2 (dnpg run stops the run on it)
        raise UserError(done.reason)
    return 0
