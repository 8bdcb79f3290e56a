"""The coordinator process: its core behind a Zenoh node, the live set from liveliness tokens.

* A token that disappears while the router link is up means that agent is dead (SIGKILL: within
  milliseconds; frozen: after its lease) — once it has stayed gone ``DOWN_AFTER_S``. When the
  router itself goes away every token disappears at once: the link is down, so nothing is
  concluded; after the link is back, tokens that have not returned within ``REJOIN_GRACE_S``
  are dead.
* The core re-requests a stalled round (``tick``), which is how a restarted envserver, a
  restarted coordinator or a router restart resumes where the run was.
* Every round boundary the core is checkpointed (RUN_DIR/checkpoints/coordinator.ckpt) and
  RUN_DIR/status.json is rewritten (what ``dnpg status`` shows). A restarted coordinator resumes
  from its checkpoint; metrics.jsonl is the truth for which rows were written.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

from coordinator.core import CoordCore
from dnpg.store.summary import build_summary
from dnpg.wire import protocol as pr
from dnpg.store.checkpoint import Checkpoints
from dnpg.net.node import Node
from dnpg.model.problem import Problem
from dnpg.store.rundir import RunDir, atomic_write
from dnpg.net.process import _lease_ms, load_run, setup_logging
from dnpg.net.security import client_auth

log = logging.getLogger("dnpg")

EXIT_PEER_LOST = 3
EXIT_STALLED = 4
DOWN_AFTER_S = 0.25
REJOIN_GRACE_S = 1.5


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


class CoordinatorShell:
    def __init__(self, problem: Problem, run: str, run_dir: Path, connect: list[str], lease_ms: int,
                 auth: dict | None = None):
        self.p, self.run, self.run_dir = problem, run, Path(run_dir)
        self.sc = problem.scenario
        self.rd = RunDir(run_dir)
        self.core = CoordCore(problem, run)
        self.ckpt = Checkpoints(run_dir, run, "coordinator")
        self.node = Node(self.core, "coord", 0, connect, run, lease_ms=lease_ms, extra_json5=auth)
        self.lock = threading.Lock()
        self.tokens: dict[str, float | None] = {}  # name -> None (present) or the time it went away
        self.connected_since: float | None = None
        self.t0 = time.monotonic()
        self.root = pr.Keys(run).alive_prefix

    # ---- liveliness --------------------------------------------------------------------------
    def _on_put(self, key: str) -> None:
        with self.lock:
            self.tokens[key.removeprefix(self.root)] = None

    def _on_delete(self, key: str) -> None:
        with self.lock:
            self.tokens[key.removeprefix(self.root)] = time.monotonic()

    def _present(self, name: str) -> bool:
        with self.lock:
            return name in self.tokens and self.tokens[name] is None

    def _reconcile(self, now: float) -> list:
        """Tell the core who came and went, unless the router link is (or just was) down."""
        if not list(self.node.shell.session.info.routers_zid()):
            self.connected_since = None
            return []
        if self.connected_since is None:
            self.connected_since = now
        out, t = [], now - self.t0
        with self.lock:
            tokens = dict(self.tokens)
        for i in range(1, self.p.n + 1):
            gone = tokens.get(f"agent/{i}", now)
            if gone is None:
                out += self.core.agent_up(i, t)
            elif i in self.core.alive:
                wait = DOWN_AFTER_S if gone >= self.connected_since else REJOIN_GRACE_S
                if now - max(gone, self.connected_since) >= wait:
                    log.warning("agent %d is gone (liveliness token deleted) in round %d", i, self.core.round)
                    out += self.core.agent_down(i, t)
        return out

    # ---- main --------------------------------------------------------------------------------
    def main(self) -> int:
        core, node, sc = self.core, self.node, self.sc
        try:
            node.announce()
            node.shell.watch_liveliness(f"{self.root}**", self._on_put, self._on_delete)
            state = self.ckpt.load()
            if state is None:
                code = self._wait_for_everyone()
                if code is not None:
                    return code
                core.alive = {i for i in range(1, self.p.n + 1) if self._present(f"agent/{i}")}
                node.publish(core.start(time.monotonic() - self.t0))
            else:
                core.restore(state, time.monotonic() - self.t0, last_written_round(self.run_dir / "metrics.jsonl"))
                log.info("resumed from checkpoint in round %d (%d rows written)", core.round, core.written + 1)
            return self._loop()
        finally:
            node.close()

    def _wait_for_everyone(self) -> int | None:
        want = {"env/0"} | {f"agent/{i}" for i in range(1, self.p.n + 1)}
        t_wait = time.monotonic()
        while not all(self._present(w) for w in want):
            if self.node.shell.stop.is_set():
                return 130
            if time.monotonic() - t_wait > self.sc.runtime.start_timeout_s:
                missing = sorted(w for w in want if not self._present(w))
                log.error("not announced within %.0f s: %s", self.sc.runtime.start_timeout_s, ", ".join(missing))
                return EXIT_PEER_LOST
            time.sleep(0.01)
        return None

    def _loop(self) -> int:
        core, node, sc = self.core, self.node, self.sc
        last_progress, final, seen = time.monotonic(), [], None
        while not core.finished and not node.shell.stop.is_set():
            now = time.monotonic()
            out = self._reconcile(now)
            msg = node.receive(0.05)
            if msg is not None:
                out += core.handle(msg, time.monotonic() - self.t0)
            out += core.tick(time.monotonic() - self.t0)
            final += [o for o in out if isinstance(o.msg, pr.Stop)]  # sent once summary.json is written
            rows = core.drain_rows()
            if rows:
                self.rd.append_rows(rows)
                last_progress = time.monotonic()
            if rows or (core.round, len(core.events)) != seen:  # a round boundary or a fault event
                seen = (core.round, len(core.events))
                self.ckpt.write(core.checkpoint(time.monotonic() - self.t0))
                self._status()
            node.publish([o for o in out if not isinstance(o.msg, pr.Stop)])
            if time.monotonic() - last_progress > sc.runtime.round_timeout_s:
                log.error("round %d stalled: nothing completed within %.0f s", core.round, sc.runtime.round_timeout_s)
                return EXIT_STALLED
        if not core.finished:
            return 130
        summary = build_summary(self.p, mode="distributed", run=self.run, rounds=core.K,
                                J_initial=core.J_initial, J_final=core.J_final,
                                wall_s=time.monotonic() - self.t0 - (core.t_start or 0.0),
                                digests=core.last_digests,
                                extra={"rejected": dict(node.rejected), "faults": core.events,
                                       "agent_stats": {str(i): d for i, d in sorted(core.agent_stats.items())}},
                                J_half_width=core.J_half_width)
        self.rd.write_json("summary.json", summary)
        self._status()
        node.publish(final)
        log.info("finished %d rounds in %.1f s", core.K, summary["wall_s"])
        return 0

    def _status(self) -> None:
        core = self.core
        stalls = [e for e in core.events if e["event"] == "resend"]
        status = {"run": self.run, "round": core.round, "rows": core.written + 1, "rounds": core.K,
                  "finished": core.finished, "last_J": core.last_J, "alive": sorted(core.alive),
                  "live": core.round_live.get(core.round, []), "isolated": core.round_iso.get(core.round, []),
                  "resends": len(stalls), "max_stall_s": core.max_stall,
                  "events": core.events[-20:], "updated": time.time()}
        atomic_write(self.run_dir / "status.json", json.dumps(status, indent=1) + "\n", fsync=False)


def coordinator_main(run_dir: Path, connect: list[str], run: str | None = None, secret: Path | None = None) -> int:
    from coordinator.shell import CoordinatorShell
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("coordinator", 0)
    return CoordinatorShell(problem, run, run_dir, connect, _lease_ms(problem), auth).main()
