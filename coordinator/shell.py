"""``dnpg coordinator``: the coordinator's core behind a Zenoh node (the round clock, the live set, the metrics).

The node feeds it the liveliness tokens of every process and the state of its router link; the core decides
who is alive (``coordinator.liveness``). What this shell does is the coordinator's files: metrics rows
(RUN_DIR/metrics.jsonl, appended and flushed), what timing decided (RUN_DIR/decisions.jsonl, appended and flushed
before the checkpoint and the messages that follow from it: dnpg.wire.decisions), the checkpoint at every round boundary
(RUN_DIR/checkpoints/coordinator.ckpt; a restarted coordinator resumes from it, and metrics.jsonl is the truth
for which rows were written), RUN_DIR/status.json (what ``dnpg status`` shows) and, when the core says
Finished, summary.json -- before the Stop that follows it goes out.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from coordinator.core import CoordCore
from dnpg.net.node import Node
from dnpg.net.process import lease_ms, load_run, setup_logging
from dnpg.net.security import client_auth
from dnpg.store.checkpoint import Checkpoints
from dnpg.store.rundir import RunDir, atomic_write
from dnpg.store.summary import build_summary
from dnpg.wire import protocol as pr
from dnpg.wire.machine import Checkpoint, Decided, Finished, Rows, Status

log = logging.getLogger("dnpg")


def last_written_round(path: Path) -> int:
    """The round of the last complete row of metrics.jsonl (-1: none); a torn last line is cut off."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return -1
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        path.write_bytes(data)
    lines = [ln for ln in data.splitlines() if ln.strip()]
    return json.loads(lines[-1])["round"] if lines else -1


def coordinator_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("coordinator", 0)
    rd, core = RunDir(run_dir), CoordCore(problem, run)
    ckpt = Checkpoints(run_dir, run, "coordinator")
    (rd.path / "decisions.jsonl").touch()  # appended to (a restarted coordinator goes on with it)

    def status(ins: Status) -> None:
        atomic_write(rd.path / "status.json", json.dumps({**ins.status, "updated": time.time()}, indent=1) + "\n",
                     fsync=False)

    def finished(ins: Finished) -> None:
        if ins.code:
            log.error("%s", ins.reason)
            return
        rd.write_json("summary.json", build_summary(problem, mode="distributed", run=run, **ins.result))
        log.info("finished %d rounds in %.1f s", ins.result["rounds"], ins.result["wall_s"])

    node = Node(core, connect, run, max_bytes=pr.message_cap(problem), lease_ms=lease_ms(problem), extra_json5=auth,
                watch_tokens=True, tick_s=0.05,
                on={Rows: lambda ins: rd.append_rows(ins.rows), Checkpoint: lambda ins: ckpt.write(ins.state),
                    Decided: lambda ins: rd.append_lines("decisions.jsonl", ins.entries),
                    Status: status, Finished: finished})
    try:
        state = ckpt.load()
        if state is not None:
            core.restore(state, node.now(), last_written_round(rd.path / "metrics.jsonl"))
            log.info("resumed from checkpoint in round %d (%d rows written)", core.round, core.written + 1)
        done = node.serve()
        return 130 if done is None else done.code
    finally:
        node.close()
