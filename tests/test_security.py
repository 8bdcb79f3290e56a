"""Authentication and access control with real Zenoh sessions against a router with auth + ACL.

The router is ``python -m dnpg.net.router`` with the dictionary and ACL that dnpg.security provisions for
a path-1-1 run; every other session is a client holding one process's credentials. Every wait is a
condition with a deadline; the router is stopped by PID in a fixture.
"""
from __future__ import annotations

import json
import os
import stat
import subprocess
import threading

import pytest

from agent.core import AgentCore
from coordinator.core import CoordCore
from dnpg.wire import routes
from dnpg.net import security as sec
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.store.rundir import RunDir
from dnpg.net.router import spawn_router, stop_process
from dnpg.net.transport import Shell, client_config, free_port, wait_until
from envserver.core import EnvCore
from tests.e2e import DNPG, ROOT

pytestmark = pytest.mark.e2e
RUN = "run-sec"


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario(ROOT / "scenarios" / "path-1-1.toml"))


@pytest.fixture(scope="module")
def secured(problem, tmp_path_factory):
    """(endpoint, RunSecrets, run_dir): a router requiring auth with the run's ACL."""
    run_dir = tmp_path_factory.mktemp("secured")
    RunDir(run_dir).create(problem.scenario)
    (run_dir / "run.json").write_text(json.dumps({"run": RUN}))
    secrets = sec.provision(run_dir, problem, RUN)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = spawn_router(endpoint, run_dir / "router.ready", dictionary=secrets.dictionary, acl=secrets.acl,
                        timeout=90)
    try:
        yield endpoint, secrets, run_dir
    finally:
        stop_process(proc)


class Inbox:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.items]

    def has(self, key: str, payload: bytes) -> bool:
        with self.lock:
            return (key, payload) in self.items


def session(endpoint: str, secrets: sec.RunSecrets, user: str) -> Shell:
    return Shell(client_config([endpoint], **sec.client_auth(secrets.secret(user))), handle_signals=False)


def test_another_agents_reward_never_arrives(secured):
    """agent 2 subscribes to agent 1's reward key (exact, * and **) while the envserver publishes there:
    it receives nothing of it; agent 1 and the recorder receive every one; the coordinator, which reads only
    reports, evaluations and control requests, receives none even when it asks for everything."""
    endpoint, secrets, _ = secured
    k = routes.Keys(RUN)
    names = ["envserver", "agent-1", "agent-2", "coordinator", "recorder"]
    shells = {u: session(endpoint, secrets, u) for u in names}
    try:
        spy = {expr: Inbox() for expr in (k.reward(1), f"{k.root}/env/reward/*", f"{k.root}/env/**", f"{k.root}/**")}
        for expr, box in spy.items():
            shells["agent-2"].subscribe(expr, box)
        own1, own2, coord, coord_r, rec = Inbox(), Inbox(), Inbox(), Inbox(), Inbox()
        shells["agent-1"].subscribe(k.reward(1), own1)
        shells["agent-2"].subscribe(k.reward(2), own2)
        shells["coordinator"].subscribe(f"{k.root}/**", coord)
        shells["coordinator"].subscribe(k.reward(1), coord_r)
        shells["recorder"].subscribe(f"{k.root}/**", rec)
        env = shells["envserver"]
        n = 0

        def delivered() -> bool:  # publish until one reward has reached every legitimate reader
            nonlocal n
            n += 1
            env.put(k.reward(1), b"r1-%d" % n)
            env.put(k.reward(2), b"r2-%d" % n)
            return any(own1.has(k.reward(1), b"r1-%d" % j) and rec.has(k.reward(1), b"r1-%d" % j)
                       and own2.has(k.reward(2), b"r2-%d" % j) for j in range(1, n + 1))

        wait_until(delivered, 30, interval=0.05, what="rewards delivered to their owners")
        for i in range(20):  # 20 more while every spy subscription is certainly declared
            env.put(k.reward(1), b"late-%d" % i)
        env.put(k.reward(2), b"fence")
        wait_until(lambda: own2.has(k.reward(2), b"fence") and own1.has(k.reward(1), b"late-19"), 20,
                   what="the fence")
        for expr, box in spy.items():
            assert k.reward(1) not in box.keys(), (expr, box.keys())
        assert k.reward(2) in spy[f"{k.root}/**"].keys()  # the spy works: its own reward arrives (local fan-out)
        assert len(spy[f"{k.root}/**"].keys()) > 0 and rec.has(k.reward(1), b"late-19")
        assert coord.keys() == [] and coord_r.keys() == []  # the coordinator never touches a reward
    finally:
        for s in shells.values():
            s.close()


def test_forged_W_theta_report_and_token_reach_nobody(secured):
    """agent 2 publishes W, theta and report on agent 1's keys and declares agent 1's liveliness token:
    not the recorder (the trusted reader), not agent 1's neighbour, not the envserver, not the coordinator sees any."""
    endpoint, secrets, _ = secured
    k = routes.Keys(RUN)
    names = ["agent-2", "agent-3", "envserver", "coordinator", "recorder"]
    shells = {u: session(endpoint, secrets, u) for u in names}
    try:
        coord, rec, env, nb = Inbox(), Inbox(), Inbox(), Inbox()
        shells["coordinator"].subscribe(k.report("*"), coord)
        shells["recorder"].subscribe(f"{k.root}/**", rec)
        shells["envserver"].subscribe(k.theta("*"), env)
        shells["agent-3"].subscribe(k.W(2, 1), nb)  # 2-3 mix in phase 1 (1-2 in phase 0)
        alive: list[str] = []
        gone: list[str] = []
        shells["coordinator"].watch_liveliness(f"{k.root}/alive/**", alive.append, gone.append)
        spy = shells["agent-2"]
        forged = [(k.W(1, 0), b"W"), (k.W(1, 1), b"W"), (k.theta(1), b"theta"), (k.report(1), b"report")]
        spy.token(k.alive("agent", 1))
        spy.token(k.alive("agent", 2))  # its own: allowed
        n = 0

        def own_arrives() -> bool:
            nonlocal n
            n += 1
            for key, body in forged:
                spy.put(key, body)
            spy.put(k.W(2, 1), b"W2-%d" % n)
            spy.put(k.theta(2), b"t2-%d" % n)
            spy.put(k.report(2), b"r2-%d" % n)
            return any(nb.has(k.W(2, 1), b"W2-%d" % j) and rec.has(k.W(2, 1), b"W2-%d" % j)
                       and env.has(k.theta(2), b"t2-%d" % j) and coord.has(k.report(2), b"r2-%d" % j)
                       for j in range(1, n + 1))

        wait_until(own_arrives, 30, interval=0.05, what="agent 2's own W and theta")
        wait_until(lambda: k.alive("agent", 2) in alive, 10, what="agent 2's token")
        for box in (coord, rec, env, nb):
            assert not any(key in box.keys() for key, _ in forged), box.keys()
        assert k.alive("agent", 1) not in alive
        shells["agent-2"].close()
        wait_until(lambda: k.alive("agent", 2) in gone, 10, what="the token's deletion")  # liveliness still works
    finally:
        for s in shells.values():
            s.close()


def test_the_trusted_reader_sees_every_key(secured, problem):
    """The recorder receives what every role publishes (batch, reward, eval, round, W, ...)."""
    endpoint, secrets, _ = secured
    k = routes.Keys(RUN)
    shells = {u: session(endpoint, secrets, u) for u in ("envserver", "agent-1", "coordinator", "recorder")}
    try:
        rec = Inbox()
        shells["recorder"].subscribe(f"{k.root}/**", rec)
        pubs = [("envserver", k.batch), ("envserver", k.eval), ("envserver", k.reward(3)), ("coordinator", k.round),
                ("agent-1", k.W(1, 0)), ("agent-1", k.theta(1)), ("agent-1", k.report(1))]

        def all_seen() -> bool:
            for user, key in pubs:
                shells[user].put(key, b"x")
            return all(key in rec.keys() for _, key in pubs)
        wait_until(all_seen, 20, interval=0.05, what="every key at the trusted reader")
    finally:
        for s in shells.values():
            s.close()


def test_wrong_password_or_none_cannot_connect(secured):
    endpoint, secrets, _ = secured
    wrong = {"transport/auth/usrpwd/user": "agent-1", "transport/auth/usrpwd/password": "not-the-password"}
    for extra in (wrong, {}, {"transport/auth/usrpwd/user": "nobody", "transport/auth/usrpwd/password": "x"}):
        with pytest.raises(Exception):
            Shell(client_config([endpoint], open_timeout_ms=1500, **extra), handle_signals=False).close()


def test_cli_with_wrong_or_missing_secret_exits_in_one_line(secured, tmp_path):
    """dnpg agent with a wrong password: one line naming the problem, non-zero, no hang; a missing file: exit 2."""
    endpoint, secrets, run_dir = secured
    bad = tmp_path / "bad.secret"
    bad.write_text(json.dumps({"user": "agent-1", "password": "wrong"}))
    base = [*DNPG, "agent", "--id", "1", "--connect", endpoint, "--run-dir", str(run_dir)]
    p = subprocess.run(base + ["--secret", str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert "cannot join the router" in line and "agent-1" in line and "--secret" in line
    for missing in (tmp_path / "nope.secret", tmp_path):
        p = subprocess.run(base + ["--secret", str(missing)], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "--secret" in p.stderr


def test_secret_files_are_private_and_fresh(problem, tmp_path):
    s1 = sec.provision(tmp_path, problem, RUN)
    assert stat.S_IMODE(os.stat(s1.dir).st_mode) == 0o700
    for f in [*s1.files.values(), s1.dictionary, s1.acl]:
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    users = {sec.read_secret(f).user for f in s1.files.values()}
    assert users == {"coordinator", "envserver", "recorder", "cli"} | {f"agent-{i}" for i in range(1, problem.n + 1)}
    lines = s1.dictionary.read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == sorted(users)
    assert len({line.split(":", 1)[1] for line in lines}) == len(lines)  # every password differs
    old = s1.dictionary.read_text()
    s2 = sec.provision(tmp_path, problem, RUN)
    assert s2.dictionary.read_text() != old and not (s1.dir / f"{sec.TEST_USER}.secret").exists()


def test_acl_matches_what_the_cores_subscribe(problem):
    """Each role's ACL grants exactly the keys its core subscribes to (both come from the route table; a drift
    would stall a run), and the coordinator reads no W and no reward."""
    perms, k = sec.permissions(problem, RUN), routes.Keys(RUN)
    for i in range(1, problem.n + 1):
        assert set(perms[f"agent-{i}"]["subscribe"]) == set(AgentCore(problem, i, RUN).subscriptions())
        assert k.resend in perms[f"agent-{i}"]["subscribe"] and k.reward(i) in perms[f"agent-{i}"]["subscribe"]
    assert set(perms["envserver"]["subscribe"]) == set(EnvCore(problem, RUN).subscriptions())
    assert set(perms["coordinator"]["subscribe"]) == set(CoordCore(problem, RUN).subscriptions()) \
        == {k.report("*"), k.decision("*"), k.eval, k.request}
    assert perms["coordinator"]["watch"] == [f"{k.alive_prefix}**"]
    assert perms["cli"] == {"publish": [k.request], "subscribe": [k.ack], "token": [], "watch": []}
    assert perms["recorder"]["publish"] == []
    acl = sec.access_control(perms)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    reward_rules = [r for r in acl["rules"] if r["id"].startswith("agent-2:") and "put" in r["messages"]
                    and r["flows"] == ["egress"]]
    assert [x for r in reward_rules for x in r["key_exprs"] if "/env/reward/" in x] == [k.reward(2)]


def test_agents_are_clients_that_never_listen(secured):
    """The config an agent's Node opens: mode client, no listen endpoint, connect to the router only."""
    endpoint, secrets, _ = secured
    cfg = client_config([endpoint], **sec.client_auth(secrets.secret("agent-1")))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("connect/endpoints")) == [endpoint]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "agent-1"
