"""Serial mode (``dnpg sim``): every core of a run in one process, wired over the in-memory bus.

This is the reference a distributed run must equal bit for bit. Messages are immutable
pydantic objects whose tensors are raw float64 bytes, so passing them by reference is exact;
``wire=True`` sends every one through the msgpack codec as on Zenoh. With ``replay`` (dnpg.run.replay) the cores
take a run's decisions (dnpg.wire.decisions): an agent resumes from its own replayed checkpoint where the run's
did, and a round starts only once nothing else is left to deliver (every agent got as far in the round as the run's
did). The wiring, one line per connection, is the whole data flow of Algorithm 1:
"""
from __future__ import annotations

import time
import uuid
from pathlib import Path

from agent.core import AgentCore
from dnpg.errors import UserError
from coordinator.core import CoordCore
from dnpg.store.summary import build_summary
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.machine import Checkpoint, Decided, Defer, Finished, Link, Publish, Rows, Token
from dnpg.wire.bus import Bus
from dnpg.model.problem import Problem
from dnpg.run.display import Display
from dnpg.msglog.recorder import BusTap, open_serial_log  # message log
from dnpg.store.rundir import RunDir
from envserver.core import EnvCore


def run_serial(problem: Problem, out: str | Path, run: str | None = None, progress: bool = True,
               wire: bool = False, record: str = "off", record_every: int = 10, replay=None) -> dict:
    """Run to the end and write the run directory. ``wire``: encode/decode every message with the
    real codec (slower; the result is the same bits, asserted by the tests). ``record`` (sample | all |
    off) and ``record_every``: the message log RUN_DIR/messages.mcap (dnpg.msglog.recorder). ``replay``: a
    dnpg.run.replay.Replay (the run's decisions; a replay that stalls returns what it got, ``stalled`` set)."""
    run = run or f"sim-{uuid.uuid4().hex[:8]}"
    rd = RunDir(out).create(problem.scenario)
    (rd.path / "decisions.jsonl").write_text("")
    bus = Bus()
    t0 = time.perf_counter()
    clock = lambda: time.perf_counter() - t0  # noqa: E731  (the caller's time every core gets)
    forced = replay.decisions if replay is not None else None
    coord = CoordCore(problem, run, forced)
    env = EnvCore(problem, run, forced=forced)
    agents = {i: AgentCore(problem, i, run, forced) for i in range(1, problem.n + 1)}
    bar = Display(problem.scenario.train.rounds, f"sim {problem.scenario.name}", enabled=progress)
    keys = routes.Keys(run)
    # message log (dnpg.msglog.recorder): a bus tap sees every delivered message, as the recorder process does
    mlog = open_serial_log(rd.path, run, record, record_every, problem.scenario.train.rounds)
    if mlog is not None:
        bus.taps.append(BusTap(mlog))
    result: dict = {}

    def execute(instructions, core) -> None:
        """What the Zenoh shells do, in one process: messages onto the bus, rows into metrics.jsonl, deferred work
        right after what came before it; checkpoints and status files are for processes that can die, rejections
        were counted by the cores."""
        for ins in instructions:
            if type(ins) is Publish:
                bus.publish(ins.key, pr.encode(ins.msg) if wire else ins.msg)
            elif type(ins) is Rows:
                rd.append_rows(ins.rows)
                r = ins.rows[-1]
                bar.update(r["round"] + 1, J=f"{r['J']:.5f}" if r["J"] is not None else "-")
            elif type(ins) is Defer:
                execute(core.handle(ins.event, clock()), core)
            elif type(ins) is Decided:
                rd.append_lines("decisions.jsonl", ins.entries)
            elif type(ins) is Checkpoint and replay is not None and core.role == "agent":
                replay.checkpoint(core.ident, ins.state)
            elif type(ins) is Finished and ins.result:  # the coordinator's: row K-1 and J(theta(K)) are in
                result.update(ins.result)
            elif type(ins) is Finished and ins.code:  # the envserver's env failed: one line, exit 2 (rows so far kept)
                raise UserError(ins.reason)

    def connect(core) -> None:
        def handler(key: str, payload) -> None:
            msg = pr.decode(payload) if wire else payload
            routes.check(keys, key, msg)
            the = core
            if core.role == "agent":  # a replay may start agent i's process again (the core it resumes as)
                if replay is not None and msg.kind == "round":
                    agents[core.ident] = replay.resumed(core.ident, msg.round) or agents[core.ident]
                the = agents[core.ident]
            execute(the.handle(msg, clock()), the)
        for expr in core.subscriptions():
            bus.subscribe(expr, handler)

    connect(coord)                 # reports (agents -> coord), evaluations (env -> coord)
    connect(env)                   # round clock (coord -> env), theta_i(k) (agents -> env)
    for a in agents.values():      # round clock, batch, own reward (env -> agent i), neighbours' W_j(t)
        connect(a)
    if replay is not None:
        bus.taps.append(replay.tap)  # the per-step W digests it is compared by
        bus.held = {keys.round, keys.stop}  # a round starts once every agent got as far as the run's did
    execute(announce(coord, clock()), coord)
    bus.run(until=lambda: bool(result))
    bar.close()
    if mlog is not None:  # message log: what is still queued (the final Stop) is logged, then the file is finished
        for key, payload in [*bus.queue, *bus.later]:
            BusTap(mlog)(key, payload)
        mlog.close()
    if not result and replay is not None:  # a replay that cannot go on: what it got, for the comparison
        replay.stalled = coord.round
        result.update(coord.result(clock()))
    if not result:
        raise RuntimeError("serial run stalled: the bus ran dry before the last round")
    result["wall_s"] = time.perf_counter() - t0
    result["digests"] = result["digests"] or _digests(list(agents.values()))
    result["extra"] = {**result["extra"], "messages": bus.count}
    summary = build_summary(problem, mode="serial", run=run, **result)
    rd.write_json("summary.json", summary)
    return summary


def announce(coord: CoordCore, now: float) -> list:
    """Every process is there at once (what their liveliness tokens tell the distributed coordinator): round 0."""
    out = coord.handle(Link(True), now)
    for name in ["env/0", *(f"agent/{i}" for i in range(1, coord.n + 1))]:
        out += coord.handle(Token(name, True), now)
    return out


def _digests(agents: list[AgentCore]) -> dict:
    from dnpg.model.networks import digest
    return {a.i: {"theta": digest(a.theta), "W": digest(a.W)} for a in agents}
