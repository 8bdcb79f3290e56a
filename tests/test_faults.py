"""Robustness end to end: processes killed with kill -9 from outside, restarted, isolated, healed."""
from __future__ import annotations

import json
import os
import signal

import msgpack
import pytest

from tests.e2e import alive, dnpg, kill_all, metrics_rows, pids, start, wait_for

pytestmark = pytest.mark.e2e
FAST = ["--set", "critic.T_c=20", "--set", "runtime.resend_s=1.0"]


def rows(run_dir):
    return [json.loads(line) for line in open(run_dir / "metrics.jsonl") if line.strip()]


def current_pid(run_dir, key: str) -> int:
    procs = json.loads((run_dir / "processes.json").read_text())
    name = lambda p: p["role"] if p["role"] != "agent" else f"agent-{p['id']}"
    return [p for p in procs if name(p) == key and p.get("current", True)][-1]["pid"]


def checkpoint_round(run_dir, name: str) -> int:
    data = msgpack.unpackb((run_dir / "checkpoints" / f"{name}.ckpt").read_bytes(), raw=False, strict_map_key=False)
    return data["state"]["round"]


def finish(proc, run_dir, timeout=400):
    try:
        proc.wait(timeout=timeout)
    except Exception:
        raise AssertionError(f"dnpg run did not finish; last rows {metrics_rows(run_dir)}")
    err = proc.stderr.read()
    assert proc.returncode == 0, err
    return err


def assert_every_round_once(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert [r["round"] for r in rows(run_dir)] == list(range(s["rounds"]))
    assert s["J_final"] is not None
    return s


def stop_soon(run_dir, proc, after: int):
    """Let ``after`` more rounds pass, then `dnpg stop` (the run finishes at the next round boundary)."""
    target = metrics_rows(run_dir) + after
    wait_for(lambda: metrics_rows(run_dir) >= target, 240, f"round {target}")
    assert "stopping after round" in dnpg("stop", str(run_dir)).stdout
    return finish(proc, run_dir)


def test_agent_killed_mid_round_rejoins_from_checkpoint(tmp_path):
    """kill -9 of agent 3 mid-round: every round completes once, the live set shows the gap, and after
    `dnpg restart` agent 3 rejoins from its checkpoint. Live isolate/heal of agents 2 and 5 on the way."""
    run_dir, K = tmp_path / "run", 100000
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", f"train.rounds={K}", *FAST, "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 4, 240, "four rounds")
        victim = current_pid(run_dir, "agent-3")
        os.kill(victim, signal.SIGKILL)  # from outside, as `kill -9` would
        wait_for(lambda: not alive(victim), 10, "agent 3 to die")
        wait_for(lambda: any(3 not in r["live"] for r in rows(run_dir)), 120, "a round without agent 3")
        ckpt = checkpoint_round(run_dir, "agent-3")
        out = dnpg("restart", str(run_dir), "3").stdout
        assert "restarted agent 3" in out
        wait_for(lambda: rows(run_dir)[-1]["live"] == [1, 2, 3, 4, 5, 6], 120, "agent 3 back in the live set")
        iso = dnpg("isolate", str(run_dir), "2", "5").stdout
        first = int(iso.split("from round ")[1].split()[0])
        wait_for(lambda: metrics_rows(run_dir) > first + 2, 120, "isolated rounds")
        healed = dnpg("heal", str(run_dir), "2", "5").stdout
        back = int(healed.split("from round ")[1].split()[0])
        st = json.loads(dnpg("status", str(run_dir), "--json").stdout)
        assert st["agents"]["3"]["state"] in ("live", "isolated") and st["round"] is not None
        stop_soon(run_dir, proc, 3)
    finally:
        kill_all(run_dir, proc)
    s = assert_every_round_once(run_dir)
    rs = rows(run_dir)
    gap = [r["round"] for r in rs if 3 not in r["live"]]
    assert gap and gap == list(range(gap[0], gap[-1] + 1))  # one contiguous gap
    resumed = [r for r in rs if "3" in r["resumed"]]
    assert len(resumed) == 1 and resumed[0]["resumed"]["3"] == ckpt and resumed[0]["round"] == gap[-1] + 1
    assert all(r["isolated"] == [2, 5] for r in rs if first <= r["round"] < back)
    assert all(r["isolated"] == [] for r in rs if r["round"] < first or r["round"] >= back)
    events = {e["event"] for e in s["faults"]}
    assert {"dead", "rejoins", "resumed", "isolated", "healed"} <= events
    assert all(not alive(p) for p in pids(run_dir))


def test_services_killed_and_restarted_one_at_a_time(tmp_path):
    """kill -9 of the envserver, then the coordinator, then the router, each followed by `dnpg restart`:
    the run pauses, resumes where it was and completes every round exactly once."""
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000", *FAST,
                 "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 3, 240, "three rounds")
        for who in ("envserver", "coordinator", "router"):
            pid = current_pid(run_dir, who)
            os.kill(pid, signal.SIGKILL)
            at = metrics_rows(run_dir)
            wait_for(lambda: not alive(pid), 10, f"{who} to die")
            assert f"restarted {who}" in dnpg("restart", str(run_dir), who).stdout
            wait_for(lambda: metrics_rows(run_dir) >= at + 2, 240, f"two rounds after the {who} restart")
        err = stop_soon(run_dir, proc, 1)
        for who in ("envserver", "coordinator", "router"):
            assert f"{who} (pid" in err and "SIGKILL" in err
        assert "Traceback" not in err
    finally:
        kill_all(run_dir, proc)
    s = assert_every_round_once(run_dir)
    assert [e["process"] for e in s["process_events"] if e["event"] == "restart"] == ["envserver", "coordinator", "router"]
    assert all(not alive(p) for p in pids(run_dir))


def test_isolated_from_round_0_never_mix_a_neighbours_W(tmp_path):
    """[[faults]] isolate {2,5} at round 0 (the paper's experiment): the run completes and agents 2 and 5
    never mix a neighbour's W (message counts in summary.json and in their logs)."""
    run_dir, K = tmp_path / "run", 6
    dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", f"train.rounds={K}", *FAST,
         "--set", 'faults=[{round=0, action="isolate", agents=[2, 5]}]', "--quiet", timeout=400)
    s = assert_every_round_once(run_dir)
    assert all(r["isolated"] == [2, 5] for r in rows(run_dir))
    stats = s["agent_stats"]
    assert stats["2"]["W_mixed"] == stats["5"]["W_mixed"] == 0
    assert all(stats[str(i)]["W_mixed"] > 0 for i in (1, 3, 4, 6))
    for i in (2, 5):
        assert "W sent 0," in (run_dir / "logs" / f"agent-{i}.log").read_text()  # nobody listens to them either


@pytest.fixture()
def fake_run(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.toml").write_text(open("scenarios/path-3-2-1.toml").read())
    (d / "run.json").write_text(json.dumps({"run": "run-x", "router": "tcp/127.0.0.1:9", "launcher_pid": 0}))
    (d / "processes.json").write_text("[]")
    return d


@pytest.mark.parametrize("args, needle", [
    (["kill", "{run}", "9"], "unknown agent id 9 (agents are 1..6)"),
    (["restart", "{run}", "agent-0"], "unknown agent id 0"),
    (["isolate", "{run}", "7"], "unknown agent id 7"),
    (["heal", "{run}", "x"], "unknown agent id 'x'"),
    (["isolate", "{run}", "2", "--rounds", "5:5"], "the round range is empty"),
    (["isolate", "{run}", "2", "--rounds", "9:3"], "the round range is empty"),
    (["isolate", "{run}", "2", "--rounds", "3"], "expected A:B"),
    (["kill", "{run}", "bogus"], "unknown process 'bogus'"),
    (["restart", "{run}", "2"], "no dnpg run is supervising"),
    (["status", "{tmp}"], "not a run directory of dnpg run (no run.json)"),
    (["kill", "{tmp}/nope", "1"], "not a run directory"),
])
def test_bad_control_input_is_one_line_exit_2(fake_run, tmp_path, args, needle):
    p = dnpg(*[a.format(run=fake_run, tmp=tmp_path) for a in args], check=False, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in p.stderr


def test_frozen_agent_counts_as_dead_after_its_lease_and_rejoins(tmp_path):
    """SIGSTOP of agent 4: after its lease (runtime.lease_s) the live set drops it and the rounds go on
    without it; after SIGCONT it reconnects and rejoins at a round boundary."""
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000", *FAST,
                 "--set", "runtime.lease_s=1.0", "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 3, 240, "three rounds")
        pid = current_pid(run_dir, "agent-4")
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_for(lambda: len([r for r in rows(run_dir) if 4 not in r["live"]]) >= 2, 120, "two rounds without agent 4")
        finally:
            os.kill(pid, signal.SIGCONT)
        wait_for(lambda: 4 in rows(run_dir)[-1]["live"], 120, "agent 4 back in the live set")
        stop_soon(run_dir, proc, 1)
    finally:
        kill_all(run_dir, proc)
    s = assert_every_round_once(run_dir)
    assert [e["event"] for e in s["faults"] if e.get("agents") == [4]][:2] == ["dead", "rejoins"]


def test_impatient_resends_are_harmless_and_recorded(tmp_path):
    """A coordinator that re-requests every round (resend_s far below the round time) costs a few duplicate
    messages, not a flood: the run finishes with the serial run's digests, and the recorder logs the Resends."""
    sets = ["--set", "train.rounds=4", "--set", "critic.T_c=60", "--set", "runtime.resend_s=0.05"]
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(tmp_path / "sim"), "--quiet", *sets, timeout=120)
    run_dir = tmp_path / "run"
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--quiet", "--record", "sample", *sets,
             timeout=300)
    finally:
        kill_all(run_dir)
    s = assert_every_round_once(run_dir)
    assert s["digests"] == json.loads((tmp_path / "sim" / "summary.json").read_text())["digests"]
    assert any(e.get("event") == "resend" for e in s.get("faults", [])), s.get("faults")
    resent = [int(line.split("published ")[1].split()[0]) for p in (run_dir / "logs").glob("agent-*.log")
              for line in p.read_text().splitlines() if "resend for round" in line]
    # at most Theta and Report of rounds k-1 and k plus the last period+1 = 3 W_i(t) (the node's resend buffer),
    # never the round's T_c = 60; how many of them exist when a Resend arrives depends on the timing
    assert resent and max(resent) <= 2 * 2 + 3, resent
    out = dnpg("logs", "info", str(run_dir)).stdout
    assert "clock/resend" in out, out
