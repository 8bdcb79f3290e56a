"""Every part of dnpg on a PettingZoo scenario (MPE2 simple_spread, 3 agents): dnpg run == dnpg sim bit for bit with
the envserver killed and restarted; agents never load the env's package; an agent killed and restarted, isolate and
heal, dnpg status, dnpg logs and the dashboard's state on a live run; a NaN mid-run stops dnpg run cleanly."""
from __future__ import annotations

import json
import os
import signal

import pytest

from tests.e2e import alive, dnpg, kill_all, metrics_rows, pids, start, wait_for
from tests.test_envs_adapter import scenario_file
from tests.test_faults import assert_every_round_once, current_pid, finish, rows, stop_soon

pytestmark = pytest.mark.e2e
SPREAD = "scenarios/mpe-simple-spread.toml"
# 8 Monte Carlo episodes per J estimate: the tests compare J's bits (run == sim) and need a half-width, not a precise
# J; simple_spread's episodes in Python are nine tenths of a short run's time
SHORT = ["--set", "critic.T_c=10", "--set", "actor.batch=8", "--set", "actor.warmup=2", "--set", "train.mc_episodes=8",
         "--set", "runtime.resend_s=1.0"]


def mapped(pid: int) -> str:
    """The files a process has mapped: a C extension (pygame's, loaded by mpe2) shows here once imported."""
    try:
        return open(f"/proc/{pid}/maps").read()
    except OSError:
        return ""


def dashboard(run_dir) -> dict:
    """What dnpg dashboard's page gets (a new browser's snapshot)."""
    from dnpg.dashboard.state import RunView
    view = RunView(run_dir)
    view.poll()
    return view.snapshot()


def test_simple_spread_run_equals_sim_with_the_envserver_killed_and_restarted(tmp_path):
    """dnpg run on simple_spread: kill -9 of the envserver mid-run and `dnpg restart`: it rebuilds its env from the
    spec in config.toml and redraws the rounds from dnpg's streams, so every round is recorded once and the digests
    equal dnpg sim's. While it runs, the agents (forked from the template) have not loaded mpe2 (pygame's C
    extension is not in their memory maps); the envserver has."""
    run_dir, sim_dir, K = tmp_path / "run", tmp_path / "sim", 12
    sets = [*SHORT, "--set", f"train.rounds={K}"]
    proc = start("run", SPREAD, "--out", str(run_dir), *sets, "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 3, 240, "three rounds")
        env_pid = current_pid(run_dir, "envserver")
        agents = [current_pid(run_dir, f"agent-{i}") for i in (1, 2, 3)]
        assert "pygame" in mapped(env_pid)
        assert all(mapped(p) and "pygame" not in mapped(p) and "mpe2" not in mapped(p) for p in agents)
        os.kill(env_pid, signal.SIGKILL)
        wait_for(lambda: not alive(env_pid), 10, "the envserver to die")
        assert "restarted envserver" in dnpg("restart", str(run_dir), "envserver").stdout
        err = finish(proc, run_dir)
        assert "envserver (pid" in err and "Traceback" not in err
    finally:
        kill_all(run_dir, proc)
    s = assert_every_round_once(run_dir)
    dnpg("sim", SPREAD, "--out", str(sim_dir), *sets, "--quiet")
    sim = json.loads((sim_dir / "summary.json").read_text())
    assert s["digests"] == sim["digests"] and s["J_final"] == sim["J_final"] and s["J_star"] is None
    assert s["J_final_half_width"] > 0 and [e["process"] for e in s["process_events"] if e["event"] == "restart"] \
        == ["envserver"]
    # the resolved config.toml carries the env's spec to every process (and to other hosts: dnpg prepare)
    cfg = (run_dir / "config.toml").read_text()
    assert "[env.spec]" in cfg and "state_dim = 54" in cfg
    assert all(not alive(p) for p in pids(run_dir))


def test_simple_spread_agent_killed_restarted_isolated_healed_logs_and_dashboard(tmp_path):
    """On a live simple_spread run: kill -9 of agent 2, `dnpg restart` (it rejoins from its checkpoint), live isolate
    and heal of agents 1 and 3, `dnpg status`; the dashboard's state shows J with its Monte Carlo interval (no J*);
    after the run every round is recorded once and `dnpg logs info` reads its message log."""
    run_dir = tmp_path / "run"
    proc = start("run", SPREAD, "--out", str(run_dir), *SHORT, "--set", "train.rounds=100000",
                 "--set", "train.eval_every=3", "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 3, 240, "three rounds")
        victim = current_pid(run_dir, "agent-2")
        os.kill(victim, signal.SIGKILL)
        wait_for(lambda: not alive(victim), 10, "agent 2 to die")
        wait_for(lambda: any(2 not in r["live"] for r in rows(run_dir)), 120, "a round without agent 2")
        assert "restarted agent 2" in dnpg("restart", str(run_dir), "2").stdout
        wait_for(lambda: rows(run_dir)[-1]["live"] == [1, 2, 3], 120, "agent 2 back in the live set")
        iso = dnpg("isolate", str(run_dir), "1", "3").stdout
        first = int(iso.split("from round ")[1].split()[0])
        wait_for(lambda: metrics_rows(run_dir) > first + 2, 120, "isolated rounds")
        back = int(dnpg("heal", str(run_dir), "1", "3").stdout.split("from round ")[1].split()[0])
        st = json.loads(dnpg("status", str(run_dir), "--json").stdout)
        assert st["agents"]["2"]["state"] in ("live", "isolated")
        view = dashboard(run_dir)
        assert view["n"] == 3 and view["status"]["J_star"] is None
        ev = view["last_eval"]  # J(theta(k+1)) in row k, every 3 rounds, with its 95% Monte Carlo half-width
        assert (ev["round"] + 1) % 3 == 0 and ev["half_width"] > 0
        stop_soon(run_dir, proc, 2)
    finally:
        kill_all(run_dir, proc)
    s = assert_every_round_once(run_dir)
    rs = rows(run_dir)
    gap = [r["round"] for r in rs if 2 not in r["live"]]
    assert gap and gap == list(range(gap[0], gap[-1] + 1))
    assert len([r for r in rs if "2" in r["resumed"]]) == 1
    assert all(r["isolated"] == [1, 3] for r in rs if first <= r["round"] < back)
    assert s["J_final_half_width"] > 0  # the last round is always evaluated
    view = dashboard(run_dir)
    assert view["finished"] and view["last_eval"]["round"] == s["rounds"] - 1  # the last round: always evaluated
    out = dnpg("logs", "info", str(run_dir)).stdout
    assert "env/batch" in out and "env/reward/2" in out, out
    assert all(not alive(p) for p in pids(run_dir))
    # what the agents computed through the kill, the restart and the isolation: the run replays bit for bit
    rep = json.loads(dnpg("sim", "--replay", str(run_dir), "--out", str(tmp_path / "replay"), "--json", "--quiet").stdout)
    assert rep["equal"] and rep["digests_equal"] and rep["W_compared"] > 0, rep


def test_nan_mid_run_stops_dnpg_run_cleanly(tmp_path):
    """The env's state turns NaN after the probe: the envserver stops with one line (exit 2), dnpg run stops the run
    with it (one line, exit 2, no process left); the finished rounds and every agent's checkpoint stay."""
    f = scenario_file(tmp_path, kwargs={"n": 2, "length": 3, "horizon": 6, "nan_after": 40}, name="nan")
    f.write_text(f.read_text().replace("rounds = 4", "rounds = 400"))
    run_dir = tmp_path / "run"
    proc = start("run", str(f), "--out", str(run_dir), "--quiet")
    try:
        proc.wait(timeout=300)
        err = proc.stderr.read()
    finally:
        kill_all(run_dir, proc)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("dnpg run:")]
    assert proc.returncode == 2 and len(lines) == 1 and "the env failed: round " in lines[0], err
    assert "the env's state holds NaN or inf" in lines[0] and "Traceback" not in err
    rs = rows(run_dir)
    assert 2 <= len(rs) < 400 and [r["round"] for r in rs] == list(range(len(rs)))
    assert all((run_dir / "checkpoints" / f"agent-{i}.ckpt").exists() for i in (1, 2))
    assert not (run_dir / "summary.json").exists()
    assert all(not alive(p) for p in pids(run_dir))


def test_prepare_writes_the_env_spec_for_every_host(tmp_path):
    """dnpg prepare probes the env (in a subprocess) and writes its spec into config.toml, which every host gets: a
    process started elsewhere builds its features from it; the speaker and the listener have 3 and 5 actions."""
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    out = tmp_path / "prep"
    dnpg("prepare", "scenarios/mpe-speaker-listener.toml", "--out", str(out), "--router", "tcp/127.0.0.1:7447")
    p = Problem(load_scenario(out / "config.toml"))
    assert p.world.agents == ("speaker_0", "listener_0") and p.world.n_actions_agent.tolist() == [3, 5]
    assert p.world.state_dim == 14 and p.feature_name == "vector-split" and p.d == 15 * 6
