"""Several hosts, emulated: the router in one Linux network namespace, each agent in its own.

Each agent namespace is joined to the router's by a veth pair with private /30 addresses
(10.231.<i>.1 router side, 10.231.<i>.2 agent side) that exist only inside namespaces this test
creates (names unique per run, all deleted in a finally); no traffic reaches a real network.
Router, coordinator and envserver run in the router's namespace (the last two on its loopback);
agent i runs in namespace i (``ip netns exec``) and connects to tcp/10.231.<i>.1. The router
listens on all of these endpoints (``dnpg router --listen`` repeated). Skipped where network
namespaces are not permitted (not root, no ``ip``, EPERM).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from tests.e2e import ROOT, alive, dnpg, metrics_rows, wait_for

pytestmark = pytest.mark.e2e

DNPG_BIN = [sys.executable, "-m", "dnpg.cli"]
PORT = 7447  # a fresh namespace has every port free
N = 6


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"dnpgp{uuid.uuid4().hex[:8]}"
    p = _ip("netns", "add", probe, check=False)
    if p.returncode != 0:
        return f"`ip netns add` not permitted here: {p.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Namespaces:
    """The router namespace and N agent namespaces, each agent linked to the router by a veth pair."""

    def __init__(self, n: int):
        self.tag = f"dn{uuid.uuid4().hex[:6]}"
        self.router = f"{self.tag}r"
        self.agents = {i: f"{self.tag}a{i}" for i in range(1, n + 1)}
        self.made: list[str] = []

    def router_addr(self, i: int) -> str:
        return f"10.231.{i}.1"

    def agent_link(self, i: int) -> str:
        return f"{self.tag}y{i}"

    def create(self) -> None:
        for ns in [self.router, *self.agents.values()]:
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for i, ns in self.agents.items():
            x, y = f"{self.tag}x{i}", self.agent_link(i)
            _ip("link", "add", x, "netns", self.router, "type", "veth", "peer", "name", y, "netns", ns)
            _ip("-n", self.router, "addr", "add", f"{self.router_addr(i)}/30", "dev", x)
            _ip("-n", ns, "addr", "add", f"10.231.{i}.2/30", "dev", y)
            _ip("-n", self.router, "link", "set", x, "up")
            _ip("-n", ns, "link", "set", y, "up")

    def delete(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            _ip("netns", "del", ns, check=False)

    def run_in(self, ns: str, args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as f:
            return subprocess.Popen(["ip", "netns", "exec", ns, *DNPG_BIN, *args], cwd=ROOT, stdout=f,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


@pytest.fixture
def netns():
    why = _netns_unavailable()
    if why:
        pytest.skip(why)
    ns = Namespaces(N)
    try:
        ns.create()
        yield ns
    finally:
        ns.delete()


def _start_run(ns: Namespaces, run_dir: Path, overrides: list[str]) -> dict[str, subprocess.Popen]:
    sets = [a for o in overrides for a in ("--set", o)]
    dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router",
         f"tcp/{ns.router_addr(1)}:{PORT}", *sets)
    logs = run_dir / "logs"
    ready = logs / "router.ready"
    listen = [a for i in ns.agents for a in ("--listen", f"tcp/{ns.router_addr(i)}:{PORT}")]
    procs = {"router": ns.run_in(ns.router, ["router", "--listen", f"tcp/127.0.0.1:{PORT}", *listen,
                                             "--ready-file", str(ready)], logs / "router-0.log")}
    wait_for(lambda: ready.exists() or procs["router"].poll() is not None, 60, "the router in its namespace")
    assert procs["router"].poll() is None, (logs / "router-0.log").read_text()
    local = ["--connect", f"tcp/127.0.0.1:{PORT}", "--run-dir", str(run_dir)]
    # agents first, each from its own namespace over its veth link; the coordinator waits for their tokens
    for i, a_ns in ns.agents.items():
        procs[f"agent-{i}"] = ns.run_in(a_ns, ["agent", "--id", str(i), "--connect", f"tcp/{ns.router_addr(i)}:{PORT}",
                                               "--run-dir", str(run_dir)], logs / f"agent-{i}.log")
    procs["envserver"] = ns.run_in(ns.router, ["envserver", *local], logs / "envserver-0.log")
    procs["coordinator"] = ns.run_in(ns.router, ["coordinator", *local], logs / "coordinator-0.log")
    return procs


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for name, p in sorted(procs.items(), key=lambda kv: kv[0] == "router"):  # router last
        if p.poll() is None:
            p.terminate()
    for p in procs.values():
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


def _finish(procs: dict[str, subprocess.Popen], run_dir: Path, timeout: float) -> None:
    coord = procs["coordinator"]
    wait_for(lambda: coord.poll() is not None or any(p.poll() not in (None, 0) for p in procs.values()),
             timeout, "the coordinator to finish")
    bad = {k: p.returncode for k, p in procs.items() if p.poll() not in (None, 0)}
    assert not bad and coord.returncode == 0, (bad, (run_dir / "logs" / "coordinator-0.log").read_text()[-2000:])
    wait_for(lambda: all(p.poll() is not None for k, p in procs.items() if k != "router"), 30, "every process to stop")
    assert all(p.returncode == 0 for k, p in procs.items() if k != "router")


def test_run_across_namespaces_equals_sim(tmp_path, netns):
    run_dir, sim_dir = tmp_path / "run", tmp_path / "sim"
    overrides = ["train.rounds=5", "critic.T_c=20"]
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs = _start_run(netns, run_dir, overrides)
        _finish(procs, run_dir, 600)
    finally:
        _stop(procs)
    assert not any(alive(p.pid) for p in procs.values())
    sets = [a for o in overrides for a in ("--set", o)]
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(sim_dir), *sets, "--quiet")
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    assert run_s["mode"] == "distributed" and run_s["digests"] == sim_s["digests"]
    assert run_s["J_final"] == sim_s["J_final"] and metrics_rows(run_dir) == 5


def test_partition_and_heal_completes(tmp_path, netns):
    """Cut agent 3's link mid-run (a real partition), restore it: the others go on without agent 3 (its
    token goes after its lease, as a live `dnpg isolate`/dead agent would), it rejoins, the run completes."""
    run_dir = tmp_path / "run"
    rounds = 80
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs = _start_run(netns, run_dir, [f"train.rounds={rounds}", "critic.T_c=20",
                                            "runtime.step_timeout_s=2"])
        wait_for(lambda: metrics_rows(run_dir) >= 2, 300, "two rounds before the partition")
        link = netns.agent_link(3)
        _ip("-n", netns.agents[3], "link", "set", link, "down")
        cut_at = metrics_rows(run_dir)
        try:  # the others keep going without agent 3, as with `isolate 3`
            wait_for(lambda: metrics_rows(run_dir) >= cut_at + 2 or procs["coordinator"].poll() is not None, 120,
                     "two rounds during the partition")
            assert procs["coordinator"].poll() is None, "the run stopped when agent 3's link went down"
        finally:
            _ip("-n", netns.agents[3], "link", "set", link, "up")
        rows = lambda: [json.loads(line) for line in open(run_dir / "metrics.jsonl") if line.strip()]
        wait_for(lambda: any(3 not in r["live"] for r in rows()) and 3 in rows()[-1]["live"]
                 or procs["coordinator"].poll() is not None, 300, "agent 3 back after the partition")
        _finish(procs, run_dir, 600)
        assert [r["round"] for r in rows()] == list(range(rounds))
        assert any(3 not in r["live"] for r in rows()) and 3 in rows()[-1]["live"]
    finally:
        _stop(procs)
