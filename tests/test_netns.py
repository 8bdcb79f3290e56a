"""Several hosts, emulated: the router in one Linux network namespace, each agent in its own.

Each agent namespace is joined to the router's by a veth pair with private /30 addresses
(10.231.<i>.1 router side, 10.231.<i>.2 agent side) that exist only inside namespaces this test
creates (names unique per run, all deleted in a finally); no traffic reaches a real network.
Router, coordinator and envserver run in the router's namespace (the last two on its loopback);
agent i runs in namespace i (``ip netns exec``) and connects to tcp/10.231.<i>.1 (tls/ in the TLS
test). The router listens on all of these endpoints (``dnpg router --listen`` repeated), with the
dictionary and ACL of ``dnpg prepare`` (and its certificate); every process has only its own secret
file. Skipped where network namespaces are not permitted (not root, no ``ip``, EPERM).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e import ROOT, alive, dnpg, metrics_rows, wait_for
from tests.netns import DNPG_BIN, Namespaces, netns_unavailable as _netns_unavailable, ip as _ip

pytestmark = pytest.mark.e2e

PORT = 7447  # a fresh namespace has every port free
N = 6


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


def _start_run(ns: Namespaces, run_dir: Path, overrides: list[str], tls: bool = False) -> dict[str, subprocess.Popen]:
    """dnpg prepare (users, passwords, ACL; with ``tls`` a per-run CA and certificates valid for every
    router address), the router with auth + ACL (+ TLS), each process with only its own secret file."""
    sets = [a for o in overrides for a in ("--set", o)]
    proto = "tls" if tls else "tcp"
    names = [a for i in ns.agents for a in ("--tls-name", ns.router_addr(i))] if tls else []
    dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router",
         f"{proto}/{ns.router_addr(1)}:{PORT}", *sets, *(["--tls"] if tls else []), *names)
    logs, sdir = run_dir / "logs", run_dir / "secrets"
    ready = logs / "router.ready"
    listen = [a for i in ns.agents for a in ("--listen", f"{proto}/{ns.router_addr(i)}:{PORT}")]
    auth = ["--dictionary", str(sdir / "router.dictionary"), "--acl", str(sdir / "router.acl.json")]
    auth += ["--tls", str(sdir / "router.tls.json")] if tls else []
    procs = {"router": ns.run_in(ns.router, ["router", "--listen", f"{proto}/127.0.0.1:{PORT}", *listen, *auth,
                                             "--ready-file", str(ready)], logs / "router-0.log")}
    wait_for(lambda: ready.exists() or procs["router"].poll() is not None, 60, "the router in its namespace")
    assert procs["router"].poll() is None, (logs / "router-0.log").read_text()
    local = ["--connect", f"{proto}/127.0.0.1:{PORT}", "--run-dir", str(run_dir)]
    secret = lambda user: ["--secret", str(sdir / f"{user}.secret")]  # noqa: E731
    # agents first, each from its own namespace over its veth link; the coordinator waits for their tokens
    for i, a_ns in ns.agents.items():
        procs[f"agent-{i}"] = ns.run_in(a_ns, ["agent", "--id", str(i), "--connect", f"{proto}/{ns.router_addr(i)}:{PORT}",
                                               "--run-dir", str(run_dir), *secret(f"agent-{i}")], logs / f"agent-{i}.log")
    procs["envserver"] = ns.run_in(ns.router, ["envserver", *local, *secret("envserver")], logs / "envserver-0.log")
    procs["coordinator"] = ns.run_in(ns.router, ["coordinator", *local, *secret("coordinator")],
                                     logs / "coordinator-0.log")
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


def _probe(ns: str, endpoint: str, extra: dict, log: Path) -> subprocess.CompletedProcess:
    """A raw Zenoh client in namespace ``ns``: exit 0 if the router accepted its session, 3 if not."""
    code = ("import json, sys\nfrom dnpg.net.transport import client_config, open_session\n"
            "try:\n    s = open_session(client_config([sys.argv[1]], open_timeout_ms=3000, **json.loads(sys.argv[2])))\n"
            "except Exception as e:\n    print('refused:', str(e).split(' at /')[0]); sys.exit(3)\n"
            "s.close(); print('opened')\n")
    p = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code, endpoint, json.dumps(extra)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    log.write_text(p.stdout + p.stderr)
    return p


def test_tls_run_with_auth_across_namespaces_equals_sim_and_refuses_strangers(tmp_path, netns):
    """Every link encrypted (tls/ endpoints only), every process authenticated by its password and its
    certificate; digests equal dnpg sim. Then, against the same router from agent 3's namespace: a client
    with another CA, one without any credentials, and dnpg agent with another CA's file are refused;
    the right file gets in (the control)."""
    from dnpg.net import security as sec
    run_dir, sim_dir, other = tmp_path / "run", tmp_path / "sim", tmp_path / "other"
    overrides = ["train.rounds=5", "critic.T_c=20"]
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs = _start_run(netns, run_dir, overrides, tls=True)
        _finish(procs, run_dir, 600)
        sets = [a for o in overrides for a in ("--set", o)]
        dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(other), "--router", f"tls/{netns.router_addr(3)}:{PORT}",
             "--tls", *sets)
        endpoint, a_ns = f"tls/{netns.router_addr(3)}:{PORT}", netns.agents[3]
        mine = json.loads((run_dir / "secrets" / "agent-3.secret").read_text())
        foreign = json.loads((other / "secrets" / "agent-3.secret").read_text())
        cred = lambda d, t: sec.Credentials(d["user"], d["password"], t).client_json5()  # noqa: E731
        results = {what: _probe(a_ns, endpoint, extra, tmp_path / f"probe-{i}.log") for i, (what, extra) in enumerate({
            "wrong CA (this run's password, another run's CA and certificate)": cred(mine, foreign["tls"]),
            "no credentials": {},
            "own file (control)": cred(mine, mine["tls"])}.items())}
        assert {w: p.returncode for w, p in results.items()} == {
            "wrong CA (this run's password, another run's CA and certificate)": 3, "no credentials": 3,
            "own file (control)": 0}, {w: p.stdout + p.stderr for w, p in results.items()}
        wrong_ca = tmp_path / "wrong-ca.secret"
        wrong_ca.write_text(json.dumps({**mine, "tls": foreign["tls"]}))
        host = tmp_path / "intruder"  # another host's run directory: config.toml and run.json only
        host.mkdir()
        for f in ("config.toml", "run.json"):
            (host / f).write_bytes((run_dir / f).read_bytes())
        p = subprocess.run(["ip", "netns", "exec", a_ns, *DNPG_BIN, "agent", "--id", "3", "--connect", endpoint,
                            "--run-dir", str(host), "--secret", str(wrong_ca)], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and "cannot join the router" in lines[0], p.stderr
        print("dnpg agent with another CA:", lines[0])
        for w, r in results.items():
            print(f"{w}: {r.stdout.strip()}")
    finally:
        _stop(procs)
    assert not any(alive(p.pid) for p in procs.values())
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(sim_dir), *[a for o in overrides for a in ("--set", o)],
         "--quiet")
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    assert run_s["mode"] == "distributed" and run_s["digests"] == sim_s["digests"] and metrics_rows(run_dir) == 5
    assert json.loads((run_dir / "run.json").read_text())["router"] == f"tls/{netns.router_addr(1)}:{PORT}"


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
