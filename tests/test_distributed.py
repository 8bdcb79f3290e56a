"""The distributed runtime: real OS processes over Zenoh, bit-identical to serial mode."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from tests.e2e import ROOT, alive, dnpg, kill_all, metrics_rows, pids, start, wait_for

pytestmark = pytest.mark.e2e


@pytest.mark.parametrize("scenario", ["path-1-1", "path-3-2-1"])
def test_run_equals_sim_bitwise(tmp_path, scenario):
    """dnpg run (6 agent processes) and dnpg sim with the same seed give identical digests."""
    run_dir, sim_dir = tmp_path / "run", tmp_path / "sim"
    try:
        dnpg("run", f"scenarios/{scenario}.toml", "--out", str(run_dir), "--set", "train.rounds=20", "--quiet")
    finally:
        kill_all(run_dir)
    dnpg("sim", f"scenarios/{scenario}.toml", "--out", str(sim_dir), "--set", "train.rounds=20", "--quiet")
    procs = json.loads((run_dir / "processes.json").read_text())
    agents = [p for p in procs if p["role"] == "agent"]
    assert sorted(p["id"] for p in agents) == [1, 2, 3, 4, 5, 6]
    assert len({p["pid"] for p in procs}) == len(procs) == 10  # router, coordinator, envserver, recorder, 6 agents
    assert (run_dir / "messages.mcap").exists()  # recorded by default (--record sample)
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    assert run_s["mode"] == "distributed" and sim_s["mode"] == "serial"
    assert run_s["digests"] == sim_s["digests"]
    assert run_s["J_final"] == sim_s["J_final"]
    assert metrics_rows(run_dir) == 20
    for p in procs:
        assert (run_dir / p["log"]).exists()
    assert all(not alive(p["pid"]) for p in procs)


def test_run_equals_sim_bitwise_while_exploring(tmp_path):
    """With the actor stepping from round 2 and the entropy bonus on (the defaults' exploration, tau_k > 0), dnpg run
    equals dnpg sim bit for bit (the term uses only theta_i and the round's batch); the term changes the result."""
    sets = ["--set", "train.rounds=8", "--set", "actor.warmup=2", "--set", "critic.T_c=20"]
    run_dir, sim_dir, off_dir = tmp_path / "run", tmp_path / "sim", tmp_path / "off"
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), *sets, "--quiet")
    finally:
        kill_all(run_dir)
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(sim_dir), *sets, "--quiet")
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(off_dir), *sets, "--set", "actor.entropy=0", "--quiet")
    run_s, sim_s, off_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir, off_dir))
    assert run_s["digests"] == sim_s["digests"] and run_s["J_final"] == sim_s["J_final"]
    assert all(sim_s["digests"][i]["theta"] != off_s["digests"][i]["theta"] for i in sim_s["digests"])


def test_sigint_mid_round_leaves_no_process(tmp_path):
    """SIGINT on dnpg run mid-run stops every child within 5 s; none of its PIDs survive."""
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000",
                 "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 2, 120, "two rounds")
        started = pids(run_dir)
        assert len(started) == 10  # router, coordinator, envserver, recorder, 6 agents
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=8)
        assert proc.returncode == 2
        assert "interrupted" in proc.stderr.read()
        wait_for(lambda: not any(alive(p) for p in started), 5, "every child to exit")
    finally:
        kill_all(run_dir, proc)


def test_dead_child_is_reported_and_the_run_goes_on(tmp_path):
    """An agent that dies is reported by role, id and exit status; the others finish the run without it."""
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-1-1.toml", "--out", str(run_dir), "--set", "train.rounds=25",
                 "--set", "critic.T_c=20", "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 1, 120, "a round")
        victim = next(p for p in json.loads((run_dir / "processes.json").read_text()) if p["role"] == "agent" and p["id"] == 3)
        import os
        os.kill(victim["pid"], signal.SIGKILL)
        proc.wait(timeout=240)
        err = proc.stderr.read()
        assert proc.returncode == 0, err
        assert "agent 3" in err and "SIGKILL" in err and "the run goes on" in err and "Traceback" not in err
        rows = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
        assert [r["round"] for r in rows] == list(range(25)) and 3 not in rows[-1]["live"]
        wait_for(lambda: not any(alive(p) for p in pids(run_dir)), 10, "every child to exit")
    finally:
        kill_all(run_dir, proc)


def test_hostile_messages_rejected_and_result_unchanged(tmp_path):
    """Malformed messages on the run's keys are rejected and counted; the run's digests do not change."""
    run_dir, sim_dir = tmp_path / "run", tmp_path / "sim"
    rounds = 100  # the injector, started with the run, sends its 15 messages within a few rounds of the first
    proc = start("run", "scenarios/path-1-1.toml", "--out", str(run_dir), "--set", f"train.rounds={rounds}", "--set", "critic.T_c=20",
                 "--quiet", env={"DNPG_TEST_CHANNEL": "1"})  # the router's ACL lets only the test channel inject
    inj = None
    try:
        secret = run_dir / "secrets" / "tester.secret"
        wait_for(lambda: (run_dir / "run.json").exists() and secret.exists(), 120, "the run's test channel")
        info = json.loads((run_dir / "run.json").read_text())
        inj = subprocess.Popen([sys.executable, str(ROOT / "tests" / "inject.py"), info["router"], str(run_dir),
                                str(secret)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = inj.communicate(timeout=180)
        assert inj.returncode == 0, err
        injected = json.loads(out)
        assert metrics_rows(run_dir) < rounds, "the run ended before the injector was done"  # (5-6 rounds in, alone)
        proc.wait(timeout=240)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        kill_all(run_dir, proc, *([inj] if inj else []))
    dnpg("sim", "scenarios/path-1-1.toml", "--out", str(sim_dir), "--set", f"train.rounds={rounds}", "--set", "critic.T_c=20", "--quiet")
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    assert run_s["digests"] == sim_s["digests"]
    # agent 1's shell counted every hostile message sent to it, per reason (metrics rows carry the counts)
    last = [json.loads(l) for l in open(run_dir / "metrics.jsonl")][-1]
    for reason in ("msgpack", "version", "schema", "shape", "nonfinite", "sender", "run"):
        assert last["rejected"].get(reason, 0) >= injected[reason], (reason, last["rejected"])
    log = (run_dir / "logs" / "agent-1.log").read_text()
    assert "rejected message" in log
