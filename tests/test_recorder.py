"""The message log (dnpg.recorder, dnpg logs): counts, bit-identical vectors across modes, a valid MCAP file.

One module fixture records four short 3-2-1 runs (3 rounds, T_c = 10) up front: ``dnpg sim --record
all``, ``dnpg run --record all``, ``dnpg run --record sample`` (its W stream logged by the agents) and ``dnpg run
--record sample`` with agents 2 and 5 isolated.
"""
from __future__ import annotations

import collections
import json
import signal
import stat
import sys
from pathlib import Path

import pytest

from xxhash import xxh3_128_hexdigest

from tests.e2e import alive, dnpg, kill_all, metrics_rows, pids, start, wait_for

pytestmark = pytest.mark.e2e

ROUNDS, T_C, N = 3, 10, 6
SHORT = ["--set", f"train.rounds={ROUNDS}", "--set", f"critic.T_c={T_C}", "--quiet"]
ISOLATE = [2, 5]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("logs")
    d = {"sim": base / "sim", "run": base / "run", "iso": base / "iso", "sample": base / "sample"}
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(d["sim"]), "--record", "all", *SHORT, timeout=120)
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(d["run"]), "--record", "all", *SHORT, timeout=120)
    finally:
        kill_all(d["run"])
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(d["sample"]), "--record", "sample", *SHORT, timeout=120)
    finally:
        kill_all(d["sample"])
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(d["iso"]), "--set", f"topology.isolate={ISOLATE}",
             "--record", "sample", *SHORT, timeout=120)
    finally:
        kill_all(d["iso"])
    return d


def records(run_dir: Path, expr: str = "**"):
    from dnpg.msglog.logs import Log
    with Log(run_dir) as lg:
        return [(lg.rel(r.key), r) for r in lg.records(f"{lg.root}/{expr}")]


def W_by_step(run_dir: Path) -> dict:
    return {(key, r.doc["round"], r.doc["step"]): r for key, r in records(run_dir, "agent/*/W/*")}


def test_serial_log_counts_and_mode(runs):
    path = runs["sim"] / "messages.mcap"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert not (runs["sim"] / "messages.mcap.partial").exists()
    W = W_by_step(runs["sim"])
    assert len(W) == N * ROUNDS * T_C  # matchings, no isolation: every agent has a partner at every step
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    size = Problem(load_scenario("scenarios/path-3-2-1.toml")).init.W0.numel()  # N x m x d
    assert all(r.doc["W"]["stored"] and r.vectors["W"].size == size for r in W.values())
    kinds = [r.kind for _, r in records(runs["sim"])]
    assert kinds.count("theta") == N * (ROUNDS + 1) and kinds.count("stop") == 1 and kinds.count("rejected") == 0


def test_distributed_log_equals_serial_bit_for_bit(runs):
    """--record all in both modes: the same W messages (key, round, step) with the same float64 bytes."""
    run_W, sim_W = W_by_step(runs["run"]), W_by_step(runs["sim"])
    assert len(run_W) == N * ROUNDS * T_C
    assert run_W.keys() == sim_W.keys()
    for k, r in run_W.items():
        assert r.vectors["W"].tobytes() == sim_W[k].vectors["W"].tobytes(), k
        assert r.doc["W"]["xxh3_128"] == sim_W[k].doc["W"]["xxh3_128"] == xxh3_128_hexdigest(r.vectors["W"].tobytes())
    # the final round's theta messages carry theta_i(K) and W_i: their digests are the run's summary digests
    summary = json.loads((runs["run"] / "summary.json").read_text())
    final = {int(key.split("/")[1]): r for key, r in records(runs["run"], "agent/*/theta") if r.doc["round"] == ROUNDS}
    assert sorted(final) == list(range(1, N + 1))
    import hashlib
    for i, r in final.items():
        assert hashlib.sha256(r.vectors["theta"].tobytes()).hexdigest() == summary["digests"][str(i)]["theta"]
        assert r.doc["W"]["sha256"] == summary["digests"][str(i)]["W"]
    stamped = [r for _, r in records(runs["run"]) if r.pub_ns != r.log_ns]
    assert stamped  # publish times come from the Zenoh timestamps


def test_sample_W_stream_logged_by_its_senders_equals_serial(runs):
    """--record sample: the recorder never receives a W_i(t) (it does not subscribe to the W stream); each agent logs
    the W messages it put (WLog, one per round) and the log holds one W record per message, with the digest, norm,
    seq and wire size the serial log has for it, message by message."""
    from dnpg.wire import routes
    from dnpg.wire.bus import key_matches
    keys = routes.Keys("r")
    assert not any(key_matches(e, keys.W(3, 1)) for e in routes.recorder_subscriptions(keys, "sample"))
    assert routes.recorder_subscriptions(keys, "all") == [keys.all]
    fields = lambda r: (r.doc["W"]["xxh3_128"], r.doc["W"]["norm"], r.doc["seq"], r.doc["wire_bytes"])  # noqa: E731
    got = {k: fields(r) for k, r in W_by_step(runs["sample"]).items()}
    sim = {k: fields(r) for k, r in W_by_step(runs["sim"]).items()}
    assert len(got) == N * ROUNDS * T_C and got == sim
    for k, r in W_by_step(runs["sim"]).items():  # the serial log's digest is of the vector it stored
        assert xxh3_128_hexdigest(r.vectors["W"].tobytes()) == got[k][0]
    wlogs = records(runs["sample"], "agent/*/wlog")
    assert len(wlogs) == N * ROUNDS and sum(r.doc["entries"] for _, r in wlogs) == N * ROUNDS * T_C
    assert all(r.log_ns == r.pub_ns for r in W_by_step(runs["sample"]).values())  # the sender's clock at its put
    wire = W_by_step(runs["run"])  # --record all: the W stream as the recorder received it, its WLogs not expanded
    assert len(wire) == N * ROUNDS * T_C and all("W" in r.vectors for r in wire.values())


def test_isolated_agents_publish_no_W(runs):
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    problem = Problem(load_scenario(runs["iso"] / "config.toml"))
    sched, iso = problem.schedule, frozenset(ISOLATE)
    expected = {(f"agent/{i}/W/{(k * T_C + t) % sched.period}", k, t) for k in range(ROUNDS) for t in range(T_C)
                for i in range(1, N + 1) if i not in iso and sched.graph_at(k * T_C + t, iso).degree(i) > 0}
    W = W_by_step(runs["iso"])
    assert set(W) == expected and len(expected) == 2 * ROUNDS * T_C  # 3-4 at even steps, 1-6 at odd steps
    # --record sample: a per-step W_i(t) keeps its digest and norm, never its vector
    assert all(not r.doc["W"]["stored"] and "W" not in r.vectors and len(r.doc["W"]["xxh3_128"]) == 32
               for r in W.values())
    # ... theta messages (theta_i(k), W_i(k)), every 10 rounds: full vectors in round 0 and the last rounds (K-1 = 2
    # and the final evaluation K), digests only in round 1
    thetas = records(runs["iso"], "agent/*/theta")
    assert {r.doc["round"] for _, r in thetas} == set(range(ROUNDS + 1))
    for _, r in thetas:
        k = r.doc["round"]
        assert r.doc["W"]["stored"] == r.doc["theta"]["stored"] == (k != 1) and ("W" in r.vectors) == (k != 1)


def test_mcap_summary_is_valid(runs):
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    with open(runs["run"] / "messages.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        st = summary.statistics
        counts: dict[int, int] = {}
        times = []
        for schema, ch, m in reader.iter_messages():
            counts[ch.id] = counts.get(ch.id, 0) + 1
            times.append(m.log_time)
            if ch.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema"
                json.loads(schema.data), json.loads(m.data)
            else:
                assert ch.message_encoding == "raw-f64le" and len(m.data) % 8 == 0
        assert st.message_count == sum(counts.values()) > 0
        assert dict(st.channel_message_counts) == counts
        assert st.channel_count == len(summary.channels) and st.schema_count == len(summary.schemas)
        assert (st.message_start_time, st.message_end_time) == (min(times), max(times))
        assert summary.chunk_indexes and {m.name for m in reader.iter_metadata()} == {"dnpg.run", "dnpg.totals"}
    with open(runs["run"] / "messages.mcap", "rb") as f:  # a linear read checks every record and the footer
        assert sum(1 for _ in StreamReader(f, skip_magic=False).records) > st.message_count


def test_cli_info_echo_stats(runs):
    rd = str(runs["run"])
    info = dnpg("logs", "info", rd).stdout
    assert "(mode 0600)" in info and "Messages:   " in info
    per_phase = [l.split() for l in info.splitlines() if l.split()[:1] in (["agent/1/W/0"], ["agent/1/W/1"])]
    assert [l[1] for l in per_phase] == ["dnpg.W", "dnpg.W"] and "raw-f64le" in info  # matchings: two phases
    logged = [r for key, r in records(runs["run"], "agent/1/W/*")]  # every step once, plus what a Resend repeated
    assert sum(int(l[2]) for l in per_phase) == len(logged) >= ROUNDS * T_C
    assert len({(r.doc["round"], r.doc["step"]) for r in logged}) == ROUNDS * T_C
    echo = dnpg("logs", "echo", rd, "agent/1/W/*", "--once", "-l", "3").stdout
    assert echo.count("---") == 1 and "sender: agent/1" in echo and "'...'" in echo and "xxh3_128:" in echo
    norms = dnpg("logs", "echo", rd, "agent/*/W/*", "--round", "1:1", "--agent", "3", "--field", "W.norm").stdout
    vals = [l for l in norms.splitlines() if l != "---"]
    assert len(vals) == T_C and all(float(v) > 0 for v in vals)
    st = dnpg("logs", "stats", rd).stdout
    rows = {l.split()[0]: l.split() for l in st.splitlines() if l.startswith("  agent/")}
    W3 = len(records(runs["run"], "agent/3/W/*"))  # ROUNDS * T_C, plus any a Resend repeated
    assert rows["agent/3/W/*"][1] == str(W3) and rows["agent/3/W/*"][-2:] == ["0", "0"]  # rejected, missing
    assert int(rows["agent/3"][1]) >= W3 + ROUNDS + ROUNDS + 1  # W, reports, theta of rounds 0..K


def test_cli_stats_isolated_and_errors(runs, tmp_path, capsys, monkeypatch):
    from dnpg import cli

    def call(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["dnpg", *args])
        try:
            cli.main()
            rc = 0
        except SystemExit as e:
            rc = e.code
        out = capsys.readouterr()
        return rc, out.out, out.err

    rc, out, _ = call("logs", "stats", str(runs["iso"]))
    senders = {l.split()[0]: l.split() for l in out.splitlines() if l.startswith("  agent/") and l.count("/") == 1}
    assert senders["agent/2"][1] == str(2 * ROUNDS + 1) and senders["agent/2"][-1] == "0"  # theta + reports, no W
    assert all(s[-1] == "0" for s in senders.values())
    (tmp_path / "empty").mkdir()
    for args, fragment in [(("logs", "info", str(tmp_path / "nope")), "not a run directory"),
                           (("logs", "info", str(tmp_path / "empty")), "not a run directory"),
                           (("logs", "stats", str(runs["sim"] / "logs")), "not a run directory"),
                           (("logs", "echo", str(runs["run"]), "agent/1/W/*", "--round", "5:2"), "range is empty"),
                           (("logs", "echo", str(runs["run"]), "agent/9/W/*"), "no key"),
                           (("run", "x.toml", "--out", str(tmp_path / "o"), "--record", "some"), "--record")]:
        rc, out, err = call(*args)
        assert rc == 2 and fragment in err and len(err.strip().splitlines()) == 1, (args, err)
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "config.toml").write_text("")
    rc, _, err = call("logs", "info", str(tmp_path / "cfg"))
    assert rc == 2 and "no messages.mcap" in err


def test_record_off_and_stale_log(tmp_path, problem):
    from dnpg.run.serial import run_serial
    p = problem("path-3-2-1", f"train.rounds=1", "critic.T_c=2")
    run_serial(p, tmp_path, progress=False, record="sample")
    assert (tmp_path / "messages.mcap").exists()
    run_serial(p, tmp_path, progress=False, record="off")
    assert not (tmp_path / "messages.mcap").exists()


def test_sigint_finishes_the_log(tmp_path):
    """Ctrl-C on dnpg run: the recorder gets SIGTERM and still writes a complete, readable log."""
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000",
                 "--set", f"critic.T_c={T_C}", "--record", "sample", "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 2, 120, "two rounds")
        started = pids(run_dir)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        wait_for(lambda: not any(alive(p) for p in started), 5, "every child to exit")
    finally:
        kill_all(run_dir, proc)
    assert (run_dir / "messages.mcap").exists() and not (run_dir / "messages.mcap.partial").exists()
    W = W_by_step(run_dir)
    assert len({k for _, k, _ in W}) >= 2 and all(r.doc["W"]["xxh3_128"] for r in W.values())


def test_a_recorder_attached_to_a_running_run_gets_the_W_stream_from_then_on(tmp_path):
    """``dnpg recorder`` joins a ``dnpg run --record off`` mid-run: the agents see a subscriber of their wlog key and
    start logging, so every round that began after the recorder was in holds each agent's every W step."""
    import os
    run_dir, out, ready = tmp_path / "run", tmp_path / "attached.mcap", tmp_path / "rec.ready"
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000",
                 "--set", f"critic.T_c={T_C}", "--record", "off", "--quiet")
    rec = None
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 2, 120, "two rounds")
        info = json.loads((run_dir / "run.json").read_text())
        rec = start("recorder", "--connect", info["connect"], "--run-dir", str(run_dir), "--record", "sample",
                    "--ready-file", str(ready), "--out", str(out), "--secret", str(run_dir / "secrets/recorder.secret"))
        wait_for(ready.exists, 60, "the recorder")
        first = metrics_rows(run_dir) + 1  # the first round that starts after the recorder is in
        wait_for(lambda: metrics_rows(run_dir) >= first + 6, 120, "six more rounds")
        rec.send_signal(signal.SIGTERM)
        assert rec.wait(timeout=30) == 0
    finally:
        if rec is not None and rec.poll() is None:
            rec.kill()
        kill_all(run_dir, proc)
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())
    os.replace(out, tmp_path / "messages.mcap")  # Log reads RUN_DIR/messages.mcap
    W = W_by_step(tmp_path)
    # Each agent learns of the subscriber from Zenoh's matching status, a moment after the recorder is ready (a
    # round of 10 steps may pass first): from the first round every agent logged whole, every round is whole --
    # matchings, no isolation: every agent publishes at every step -- up to the round the recorder's stop cut.
    per_round = collections.Counter(kk for (_, kk, _) in W)
    whole = [k for k in sorted(per_round) if per_round[k] == N * T_C]
    assert whole and whole[0] <= first + 3, (first, dict(per_round))
    last = max(per_round)
    assert all(per_round[k] == N * T_C for k in range(whole[0], last)), dict(per_round)
    assert last - whole[0] >= 2, dict(per_round)


def test_every_message_kind_is_logged_with_its_schema(tmp_path):
    """The recorder knows every kind the protocol has (a Resend or Live once crashed it: no schema)."""
    from dnpg.msglog.logs import Log
    from dnpg.wire import protocol as pr
    from dnpg.wire import routes
    from dnpg.msglog.recorder import McapLog, message_schema
    keys = routes.Keys("kinds")
    msgs = [(keys.live, pr.Live(run="kinds", sender="coord", round=0, live=[1, 2])),
            (keys.resend, pr.Resend(run="kinds", sender="coord", round=0)),
            (keys.request, pr.Control(run="kinds", sender="cli", round=0, action="isolate", agents=[2],
                                                  request="r1")),
            (keys.ack, pr.Ack(run="kinds", sender="coord", round=0, request="r1", ok=True)),
            (keys.decision(2), pr.Decision(run="kinds", sender="agent/2", round=3, entries=[
                {"what": "out", "round": 3, "step": 1, "agents": [1]}, {"what": "stop", "round": 3, "step": 4}])),
            (keys.wlog(2), pr.WLog(run="kinds", sender="agent/2", round=0, seq=1, shape=[1, 2, 3], rounds=[0, 0],
                                   steps=[0, 1], phases=[0, 1], seqs=[1, 2], wire_bytes=[100, 100], pub_ns=[5, 6],
                                   norms=[1.5, 2.5], digests=["0" * 32, "f" * 32]))]
    assert {m.kind for _, m in msgs} | {"round", "stop", "theta", "batch", "reward", "W", "report", "eval"} \
        == set(pr.KINDS)
    for kind in pr.KINDS:
        assert message_schema(kind)["title"] == f"dnpg.{kind}"
    (tmp_path / "config.toml").write_text((Path(__file__).parent.parent / "scenarios/path-1-1.toml").read_text())
    mlog = McapLog(tmp_path / "messages.mcap", run="kinds", mode="distributed", record="sample", every=1, rounds=1,
                   publish_time="test")
    for key, m in msgs:
        assert mlog.add_payload(key, pr.encode(m), 1) is not None
    mlog.close()
    with Log(tmp_path) as lg:
        got = sorted(r.doc["kind"] for r in lg.records(f"{lg.root}/**"))
        W = [(lg.rel(r.key), r.log_ns, r.pub_ns, r.doc["step"], r.doc["W"]["norm"], r.doc["W"]["xxh3_128"])
             for r in lg.records(f"{lg.root}/agent/*/W/*")]
    assert got == sorted([*(m.kind for _, m in msgs), "W", "W"])  # a WLog: its summary and a W record per entry
    assert W == [("agent/2/W/0", 5, 5, 0, 1.5, "0" * 32), ("agent/2/W/1", 6, 6, 1, 2.5, "f" * 32)]


def test_writer_priority_follows_the_backlog():
    """The recorder's writer thread is lowered while its backlog is small, gets its own priority back above
    BACKLOG_HIGH (until it is under BACKLOG_LOW), and is never lowered where it could not be raised again."""
    from dnpg.msglog import process as rp
    calls = []
    bg = rp.Background(123, setprio=lambda which, tid, nice: calls.append((tid, nice)), getprio=lambda w, t: 0,
                       may_raise=True)
    bg.update(0)
    assert calls == [(123, rp.BACKGROUND_NICE)] and bg.low
    bg.update(rp.BACKLOG_HIGH)  # at the threshold: stays low
    bg.update(rp.BACKLOG_HIGH + 1)
    assert calls[-1] == (123, 0) and not bg.low and bg.restores == 1
    bg.update(rp.BACKLOG_LOW)  # between the thresholds: stays at its own priority
    assert len(calls) == 2
    bg.update(rp.BACKLOG_LOW - 1)
    assert calls[-1] == (123, rp.BACKGROUND_NICE)
    bg.restore()
    assert calls[-1] == (123, 0) and bg.lowered_s >= 0
    never = rp.Background(5, setprio=lambda *a: calls.append(a), getprio=lambda w, t: 0, may_raise=False)
    n = len(calls)
    never.update(0)
    never.restore()
    assert len(calls) == n and not never.low
