"""Serial mode (``dnpg sim``): every core of a run in one process, wired over the in-memory bus.

This is the reference a distributed run must equal bit for bit. Messages are immutable
pydantic objects whose tensors are raw float64 bytes, so passing them by reference is exact;
``wire=True`` sends every one through the msgpack codec as on Zenoh. The wiring, one line
per connection, is the whole data flow of Algorithm 1:
"""
from __future__ import annotations

import time
import uuid
from pathlib import Path

import torch

from agent.core import AgentCore
from coordinator.core import CoordCore
from dnpg.store.summary import build_summary
from dnpg.wire import protocol as pr
from dnpg.wire.bus import Bus
from dnpg.model.problem import Problem
from dnpg.run.progress import Progress
from dnpg.msglog.recorder import BusTap, open_serial_log  # message log
from dnpg.store.rundir import RunDir
from envserver.core import EnvCore


def run_serial(problem: Problem, out: str | Path, run: str | None = None, progress: bool = True,
               wire: bool = False, record: str = "off", record_every: int = 10) -> dict:
    """Run to the end and write the run directory. ``wire``: encode/decode every message with the
    real codec (slower; the result is the same bits, asserted by the tests). ``record`` (sample | all |
    off) and ``record_every``: the message log RUN_DIR/messages.mcap (dnpg.recorder)."""
    torch.set_num_threads(1)
    run = run or f"sim-{uuid.uuid4().hex[:8]}"
    rd = RunDir(out).create(problem.scenario)
    bus = Bus()
    t0 = time.perf_counter()
    coord = CoordCore(problem, run)
    env = EnvCore(problem, run)
    agents = [AgentCore(problem, i, run) for i in range(1, problem.n + 1)]
    bar = Progress(problem.scenario.train.rounds, f"sim {problem.scenario.name}", enabled=progress)
    keys = pr.Keys(run)
    # message log (dnpg.recorder): a bus tap sees every delivered message, as the recorder process does on Zenoh
    mlog = open_serial_log(rd.path, run, record, record_every, problem.scenario.train.rounds)
    if mlog is not None:
        bus.taps.append(BusTap(mlog))

    def connect(core, with_clock: bool = False):
        def handler(key: str, payload) -> None:
            msg = pr.decode(payload) if wire else payload
            pr.check(keys, key, msg)
            outs = core.handle(msg, time.perf_counter() - t0) if with_clock else core.handle(msg)
            for o in outs:
                bus.publish(o.key, pr.encode(o.msg) if wire else o.msg)
        for expr in core.subscriptions():
            bus.subscribe(expr, handler)

    connect(coord, with_clock=True)  # reports (agents -> coord), evaluations (env -> coord)
    connect(env)                   # round clock (coord -> env), theta_i(k) (agents -> env)
    for a in agents:              # round clock, batch, own reward (env -> agent i), neighbours' W_j(t)
        connect(a)
    for o in coord.start(0.0):
        bus.publish(o.key, pr.encode(o.msg) if wire else o.msg)
    while bus.queue and not coord.finished:
        bus.run(until=lambda: bool(coord.rows) or coord.finished)
        rows = coord.drain_rows()
        rd.append_rows(rows)
        if rows:
            r = rows[-1]
            bar.update(r["round"] + 1, J=f"{r['J']:.5f}" if r["J"] is not None else "-")
    bar.close()
    if mlog is not None:  # message log: what is still queued (the final Stop) is logged, then the file is finished
        for key, payload in bus.queue:
            BusTap(mlog)(key, payload)
        mlog.close()
    if not coord.finished:
        raise RuntimeError("serial run stalled: the bus ran dry before the last round")
    wall = time.perf_counter() - t0
    summary = build_summary(problem, mode="serial", run=run, rounds=problem.scenario.train.rounds,
                            J_initial=coord.J_initial, J_final=coord.J_final, wall_s=wall,
                            digests=coord.last_digests or _digests(agents), extra={"messages": bus.count},
                            J_half_width=coord.J_half_width)
    rd.write_json("summary.json", summary)
    return summary


def _digests(agents: list[AgentCore]) -> dict:
    from dnpg.model.networks import digest
    return {a.i: {"theta": digest(a.theta), "W": digest(a.W)} for a in agents}
