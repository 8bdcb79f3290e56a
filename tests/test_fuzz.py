"""Fuzz: hostile payloads never crash a core, never stall a run and never change its result.

In-process (fast): a serial run over the wire codec, where every legitimate message is preceded by
mutants of itself (tests/mutate.py) and followed by an exact copy, each fed through decode + check +
the receiving cores, >= 10,000 per message type. Every mutant must be rejected with a reason (or be
a valid message from its legitimate sender, which no receiver can tell apart without signatures:
those are counted and not delivered), no exception may escape, and the final digests must equal a
clean serial run's.

Live: the same mutator, restricted to defects every receiver detects whatever its state
(mutate.DEFINITE), publishes into a real ``dnpg run`` of path-1-1 over the test channel
(DNPG_TEST_CHANNEL=1); the run must finish with the serial run's digests.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest

from agent.core import AgentCore
from coordinator.core import CoordCore
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.bus import key_matches
from dnpg.wire.machine import Defer, Publish, Rejected, received
from dnpg.model.config import load_scenario
from tests.numerics_common import path_batch
from dnpg.model.problem import Problem
from dnpg.run.serial import announce, run_serial
from envserver.core import EnvCore
from tests import mutate
from tests.e2e import ROOT, dnpg, kill_all, metrics_rows, start, wait_for

RUN = "fuzz-run"
OVERRIDES = ["critic.T_c=3", "actor.batch=3", "train.rounds=2"]
KINDS = ("round", "stop", "theta", "batch", "reward", "W", "report", "eval")


def fuzzed_serial(problem: Problem, per_type: int | None, seed: int = 0):
    """A serial run over the codec; with ``per_type``, every delivery is surrounded by hostile payloads.
    Returns (coordinator core, {kind: Counter(outcome)}, legit message counts by kind)."""
    keys = routes.Keys(RUN)
    cap = pr.message_cap(problem)
    coord, env = CoordCore(problem, RUN), EnvCore(problem, RUN)
    agents = [AgentCore(problem, i, RUN) for i in range(1, problem.n + 1)]
    for c in [coord, env, *agents]:
        c.rejected = Counter()
    subs = [(e, c) for c in [coord, env, *agents] for e in c.subscriptions()]
    rng = np.random.default_rng(seed)
    outcomes: dict[str, Counter] = {k: Counter() for k in KINDS}
    legit: Counter = Counter()
    budget = dict(per_type=per_type, counts=None)
    queue: list[tuple[str, bytes]] = []
    t0 = time.perf_counter()

    def handle(core, msg):
        return core.handle(msg, time.perf_counter() - t0)

    def enqueue(instructions, core) -> None:
        for o in instructions:
            if type(o) is Publish:
                queue.append((o.key, pr.encode(o.msg)))
            elif type(o) is Defer:  # the envserver's evaluation, right after its samples
                enqueue(handle(core, o.event), core)

    def deliver(key: str, payload: bytes) -> None:
        msg = pr.decode(payload, cap)
        routes.check(keys, key, msg)
        legit[msg.kind] += 1
        for e, c in subs:
            if key_matches(e, key):
                enqueue(handle(c, msg), c)

    def hostile(key: str, payload: bytes, kind: str, receivers: list) -> None:
        """One hostile payload: it must be rejected by the codec / check or by every core it reaches."""
        try:
            msg = pr.decode(payload, cap)
            routes.check(keys, key, msg)
        except pr.ProtocolError as e:
            outcomes[kind][e.reason] += 1
            return
        fitting = [c for c in receivers if c.fits(msg) is None]
        if fitting:  # valid from its legitimate sender for at least one receiver: indistinguishable, not delivered
            outcomes[kind]["valid (not delivered)"] += 1
            return
        for c in receivers:
            before = sum(c.rejected.values())
            out = handle(c, msg)
            assert [type(o) for o in out] == [Rejected], (kind, msg, out)
            assert sum(c.rejected.values()) == before + 1, (kind, msg)
        outcomes[kind][receivers[0].fits(msg)] += 1

    def flood(key: str, payload: bytes, again: bool) -> None:
        receivers = [c for e, c in subs if key_matches(e, key)]
        kind = pr.decode(payload).kind
        n = math.ceil(budget["per_type"] / budget["counts"][kind])
        if again:
            if kind != "stop":
                hostile(key, payload, kind, receivers)  # an exact copy: a duplicate or out of its window
            return
        for m in mutate.mutants(payload, rng, n, cap):
            hostile(key, m, kind, receivers)

    enqueue(announce(coord, 0.0), coord)
    if per_type is not None:
        _, _, budget["counts"] = fuzzed_serial(problem, None)
    while queue:  # to the end: the final Stop too
        key, payload = queue.pop(0)
        if per_type is not None:
            flood(key, payload, again=False)
        deliver(key, payload)
        if per_type is not None:
            flood(key, payload, again=True)
    assert coord.finished, "the run stalled"
    return coord, outcomes, legit


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario(ROOT / "scenarios" / "path-1-1.toml", OVERRIDES))


def test_cores_survive_10000_mutants_per_message_type(problem, tmp_path):
    """>= 10,000 mutated payloads per message type through decode + check + the cores: every one is
    rejected with a reason (or is indistinguishable from its sender's real message), nothing escapes,
    and the run's digests equal the clean serial run's."""
    t0 = time.perf_counter()
    coord, outcomes, legit = fuzzed_serial(problem, per_type=10_000, seed=1)
    took = time.perf_counter() - t0
    ref = run_serial(problem, tmp_path / "ref", run=RUN, progress=False)
    assert {str(k): v for k, v in coord.last_digests.items()} == {str(k): v for k, v in ref["digests"].items()}
    assert coord.J_final == ref["J_final"]
    for kind in KINDS:
        total = sum(outcomes[kind].values())
        assert total >= 10_000, (kind, total)
        # most mutants must be caught, not waved through as "valid"
        assert outcomes[kind]["valid (not delivered)"] < 0.2 * total, (kind, outcomes[kind])
    print(json.dumps({"seconds": round(took, 1), "legit": dict(legit),
                      "outcomes": {k: dict(v) for k, v in outcomes.items()}}))
    for reason in ("msgpack", "schema", "version", "run", "sender", "kind", "shape", "nonfinite", "size", "window",
                   "duplicate", "range"):
        assert sum(o[reason] for o in outcomes.values()) > 0, reason


def test_every_reason_reaches_the_metrics_counter(problem):
    """A rejection inside a core is counted in the shared counter the shell reports (rejected in metrics)."""
    core = AgentCore(problem, 1, RUN)
    keys = routes.Keys(RUN)
    W = pr.WMsg(run=RUN, sender="agent/2", round=0, step=0, W=pr.Tensor.of(np.full(problem.init.W0.shape, 1e6)))
    routes.check(keys, keys.W(2, 0), W)
    out = core.handle(W, 0.0)
    assert [type(o) for o in out] == [Rejected] and out[0].reason == "range" and core.rejected == {"range": 1}


def test_live_mutants_are_rejected_in_every_state_through_the_shells_delivery(tmp_path):
    """The live fuzz's oracle: before every message of a serial run, definite mutants of the live templates go
    through the shells' own delivery (``machine.received``: the agent's W frame door first, then decode + check)
    to every core that subscribes to their key. Each one must be rejected and counted by every receiver -- a W
    may instead be left unread as stale, with no instruction -- and the run must end with the clean run's digests.
    (A mutant that is a valid message, e.g. a Report without a field that has a default, is indistinguishable
    from its sender's own: the live run cannot survive it unchanged, so the mutator must never send one.)"""
    over = ["critic.T_c=5", "train.rounds=3"]
    problem = Problem(load_scenario(ROOT / "scenarios" / "path-1-1.toml", over))
    keys, cap = routes.Keys(RUN), pr.message_cap(problem)
    tpl = templates_of(problem, RUN)["templates"]
    coord, env = CoordCore(problem, RUN), EnvCore(problem, RUN)
    cores = [coord, env, *(AgentCore(problem, i, RUN) for i in range(1, problem.n + 1))]
    for c in cores:
        c.rejected = Counter()
    subs = [(e, c) for c in cores for e in c.subscriptions()]
    rng, queue, sent = np.random.default_rng(3), [], Counter()

    def deliver(c, key: str, payload: bytes) -> list:
        got = received(c, keys, key, payload, cap, 0.0, getattr(c, "on_W_frame", None))
        return got if type(got) is list else c.handle(got, 0.0)

    def enqueue(instructions, core) -> None:
        for o in instructions:
            if type(o) is Publish:
                queue.append((o.key, bytes(pr.encode(o.msg))))
            elif type(o) is Defer:
                enqueue(core.handle(o.event, 0.0), core)

    enqueue(announce(coord, 0.0), coord)
    while queue:
        for tkey, payload in tpl.items():
            receivers = [c for e, c in subs if key_matches(e, tkey)]
            for m in mutate.mutants(payload, rng, 12, cap, definite=True):
                sent[tkey] += 1
                for c in receivers:
                    before, taken = sum(c.rejected.values()), getattr(c, "stats", {}).get("W_received")
                    out = deliver(c, tkey, m)
                    counted = sum(c.rejected.values()) - before
                    stale = counted == 0 and out == [] and m[:2] == pr.W_MAGIC and c.stats["W_received"] == taken
                    assert stale or (counted == 1 and [type(o) for o in out] == [Rejected]), \
                        (tkey, type(c).__name__, c.round, m[:80], out)
        key, payload = queue.pop(0)
        for c in [c for e, c in subs if key_matches(e, key)]:
            enqueue(deliver(c, key, payload), c)
    assert coord.finished and min(sent.values()) >= 500, sent
    ref = Problem(load_scenario(ROOT / "scenarios" / "path-1-1.toml", over))
    clean = run_serial(ref, tmp_path / "clean", run=RUN, progress=False)
    assert {str(k): v for k, v in coord.last_digests.items()} == {str(k): v for k, v in clean["digests"].items()}


# ---- live ----------------------------------------------------------------------------------
def templates(run_dir, run: str) -> dict:
    """One well-formed message of each type for this run, encoded (the injector mutates them)."""
    return templates_of(Problem(load_scenario(run_dir / "config.toml")), run)


def templates_of(problem: Problem, run: str) -> dict:
    sc, n, init = problem.scenario, problem.n, problem.init
    keys, T = routes.Keys(run), pr.Tensor.of
    zi = lambda *shape: np.zeros(shape, dtype=np.int64)  # noqa: E731
    c, b = sc.critic.T_c, sc.actor.batch
    msgs = {
        keys.round: pr.RoundStart(run=run, sender="coord", round=1, live=list(range(1, n + 1))),
        keys.stop: pr.Stop(run=run, sender="coord", round=0, reason="done"),
        keys.theta(1): pr.Theta(run=run, sender="agent/1", round=1, theta=T(init.theta0(1)), W=T(init.W0)),
        keys.batch: path_batch(run, problem.world, zi(c, n), zi(c, n), bs=zi(b, n), ba=zi(b, n), round=1),
        keys.reward(1): pr.Reward(run=run, sender="env", round=1, agent=1, r=T(np.full(c, -0.5))),
        keys.W(2, 1): pr.WMsg(run=run, sender="agent/2", round=1, step=0, W=T(init.W0)),
        keys.report(1): pr.Report(run=run, sender="agent/1", round=1, td_error=0.1, critic_s=0.1,
                                  theta_digest="0" * 64, W_digest="0" * 64),
        keys.eval: pr.Eval(run=run, sender="env", round=1, J=-0.1, consensus_error=0.0, forward_prob=[0.5] * n),
    }
    return {"cap": pr.message_cap(problem), "templates": {k: pr.encode(m) for k, m in msgs.items()}}


def live_fuzz(tmp_path, per_type: int, rounds: int) -> dict:
    import msgpack
    run_dir, sim_dir = tmp_path / "run", tmp_path / "sim"
    # a lease of 20 s, not 2: the flood (and a test running beside this one) must not starve a session's keepalives
    # into a lease expiry -- a fault the run would survive, but one that changes its bits
    sets = ["--set", f"train.rounds={rounds}", "--set", "critic.T_c=5", "--set", "runtime.lease_s=20"]
    proc = start("run", "scenarios/path-1-1.toml", "--out", str(run_dir), *sets, "--quiet",
                 env={"DNPG_TEST_CHANNEL": "1"})
    inj = None
    try:
        wait_for(lambda: (run_dir / "run.json").exists() and (run_dir / "secrets" / "tester.secret").exists(), 120,
                 "the run's test channel")
        info = json.loads((run_dir / "run.json").read_text())
        tpl = tmp_path / "templates.msgpack"
        tpl.write_bytes(msgpack.packb(templates(run_dir, info["run"]), use_bin_type=True))
        inj = subprocess.Popen([sys.executable, str(ROOT / "tests" / "fuzz_inject.py"), info["router"],
                                str(run_dir / "secrets" / "tester.secret"), str(tpl), str(per_type), str(run_dir)],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for(lambda: metrics_rows(run_dir) >= 1 or proc.poll() is not None, 300, "a first round")
        listening = _agents_listening(run_dir)
        out, err = inj.communicate(timeout=1800)
        assert inj.returncode == 0, err
        sent = json.loads(out.strip().splitlines()[-1])
        proc.wait(timeout=900)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        kill_all(run_dir, proc, *([inj] if inj else []))
    dnpg("sim", "scenarios/path-1-1.toml", "--out", str(sim_dir), *sets, "--quiet")
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    faults = [e for e in (json.loads(line) for line in open(run_dir / "decisions.jsonl") if line.strip())
              if e["what"] != "event" or e.get("event") != "resend"]  # a resend changes nothing
    # the run replays bit for bit from its own log, whose flood of hostile messages (the recorder logs every key)
    # the replay's comparison must pass over as the run's receivers did
    p = dnpg("sim", "--replay", str(run_dir), "--out", str(tmp_path / "replay"), "--json", "--quiet",
             check=False, timeout=600)
    assert p.returncode == 0 and json.loads(p.stdout)["equal"], (faults, p.stdout[-2000:], p.stderr[-2000:])
    if not faults:  # (the load may make the run mix someone out -- a lease, a deadline -- which its replay redoes)
        assert run_s["digests"] == sim_s["digests"]
    assert metrics_rows(run_dir) == rounds
    rejected = Counter()
    for p in (run_dir / "logs").glob("*.log"):
        assert "Traceback" not in p.read_text(), p
    for row in (json.loads(line) for line in open(run_dir / "metrics.jsonl")):
        rejected = Counter(row["rejected"])  # cumulative per agent, summed over agents: the last row has it all
    assert listening["checked"] >= 1 and listening["listening"] == [], listening  # agents never listen on a port
    assert sent["rows_after"] < rounds, sent  # the whole flood reached a running run
    return {"sent": sent, "agents_rejected": dict(rejected), "coordinator_rejected": run_s.get("rejected", {})}


def _agents_listening(run_dir) -> dict:
    """Agent processes of a live run with a listening socket (there must be none: clients of the router only)."""
    import psutil
    checked, listening = 0, []
    for p in json.loads((run_dir / "processes.json").read_text()):
        if p["role"] != "agent":
            continue
        try:
            conns = psutil.Process(p["pid"]).net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        checked += 1
        listening += [(p["id"], c.laddr) for c in conns if c.status == psutil.CONN_LISTEN]
    return {"checked": checked, "listening": listening}


@pytest.mark.e2e
def test_live_run_survives_fuzz(tmp_path):
    """A live dnpg run (9 processes) under a flood of 10,000 definite-defect mutants per message type on
    every key: it finishes with the serial run's digests, no process crashes, the agents count what they
    rejected."""
    t0 = time.monotonic()
    # rounds: outlast the flood (17 s and 47 rounds alone, 26 s and 73 rounds beside three heavy tests, on 2 cores)
    res = live_fuzz(tmp_path, per_type=10_000, rounds=300)
    assert all(n >= 10_000 for n in res["sent"]["by_kind"].values()), res["sent"]
    assert sum(res["agents_rejected"].values()) > 0
    print(json.dumps({**res, "seconds": round(time.monotonic() - t0, 1)}))
