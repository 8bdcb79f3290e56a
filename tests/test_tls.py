"""TLS on loopback: a router with the run's certificate, mutual TLS, auth and the CN-bound ACL.

Who gets in: every process with its own secret file. Who does not: a client with another run's CA, one
with the CA but no certificate, one with no TLS at all or over tcp/, one with a wrong password. A session
that presents agent 2's certificate with agent 1's password is let in by Zenoh but matches no ACL subject:
it receives nothing and what it publishes reaches nobody. dnpg's own processes refuse such a file before
joining (one line, exit 2). Every wait is a condition with a deadline; the router is stopped by PID.
"""
from __future__ import annotations

import json
import subprocess

import pytest

from dnpg.net import security as sec
from dnpg.net import tls
from dnpg.net.router import spawn_router, stop_process
from dnpg.net.transport import Shell, client_config, free_port, wait_until
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.store.rundir import RunDir
from dnpg.model.problem import agent_phase_neighbours
from dnpg.wire import routes
from tests.e2e import DNPG, ROOT, dnpg
from tests.test_security import Inbox

pytestmark = pytest.mark.e2e
RUN = "run-tls"


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario(ROOT / "scenarios" / "path-1-1.toml"))


@pytest.fixture(scope="module")
def secured(problem, tmp_path_factory):
    """(endpoint, RunSecrets, run_dir, other run's RunSecrets): a TLS router of this run."""
    run_dir, other_dir = tmp_path_factory.mktemp("tls"), tmp_path_factory.mktemp("other")
    for d in (run_dir, other_dir):
        RunDir(d).create(problem.scenario)
        (d / "run.json").write_text(json.dumps({"run": RUN}))
    names = tls.router_names(["tls/127.0.0.1:1"])
    secrets = sec.provision(run_dir, problem, RUN, tls_names=names)
    other = sec.provision(other_dir, problem, RUN, tls_names=names)  # same users and run id, another CA
    endpoint = f"tls/127.0.0.1:{free_port()}"
    proc = spawn_router(endpoint, run_dir / "router.ready", dictionary=secrets.dictionary, acl=secrets.acl,
                        tls=secrets.tls, timeout=90)
    try:
        yield endpoint, secrets, run_dir, other
    finally:
        stop_process(proc)


def _bundle(secrets: sec.RunSecrets, user: str) -> dict:
    return json.loads(secrets.secret(user).read_text())


def _open(endpoint: str, extra: dict, timeout_ms: int = 10_000) -> Shell:
    return Shell(client_config([endpoint], open_timeout_ms=timeout_ms, **extra), handle_signals=False)


def _creds(data: dict, **tls_override) -> dict:
    """Zenoh entries for the user/password of ``data`` and its TLS bundle with fields replaced."""
    return sec.Credentials(data["user"], data["password"], {**data["tls"], **tls_override}).client_json5()


def test_own_reward_arrives_over_tls_and_mixed_certificate_gets_nothing(secured, problem):
    endpoint, secrets, _, _ = secured
    k = routes.Keys(RUN)
    phase, a = agent_phase_neighbours(problem, 2)[0]  # agent 2 mixes agent a's W in this phase: it may receive it
    ua = f"agent-{a}"
    da, d2 = _bundle(secrets, ua), _bundle(secrets, "agent-2")
    env = _open(endpoint, sec.client_auth(secrets.secret("envserver")))
    good = _open(endpoint, sec.client_auth(secrets.secret(ua)))
    nb = _open(endpoint, sec.client_auth(secrets.secret("agent-2")))  # agent a's neighbour: receives its W
    # agent a's password with agent 2's certificate and key: Zenoh opens the session (both factors are
    # valid on their own), the ACL matches no subject (username AND common name), default deny
    mixed = _open(endpoint, _creds(da, cert=d2["tls"]["cert"], key=d2["tls"]["key"]))
    try:
        own, spy, w_seen = Inbox(), Inbox(), Inbox()
        good.subscribe(k.reward(a), own)
        for key in (k.reward(a), k.reward(2), k.all):
            mixed.subscribe(key, spy)
        nb.subscribe(k.W(a, phase), w_seen)
        n = 0

        def delivered() -> bool:
            nonlocal n
            n += 1
            env.put(k.reward(a), b"ra-%d" % n)
            env.put(k.reward(2), b"r2-%d" % n)
            mixed.put(k.W(a, phase), b"forged-%d" % n)
            good.put(k.W(a, phase), b"Wa-%d" % n)
            return any(own.has(k.reward(a), b"ra-%d" % j) for j in range(1, n + 1)) and \
                any(w_seen.has(k.W(a, phase), b"Wa-%d" % j) for j in range(1, n + 1))

        wait_until(delivered, 30, interval=0.05, what=f"agent {a}'s reward and W over TLS")
        for i in range(20):
            env.put(k.reward(a), b"late-%d" % i)
            mixed.put(k.W(a, phase), b"late-forged-%d" % i)
        good.put(k.W(a, phase), b"fence")
        wait_until(lambda: own.has(k.reward(a), b"late-19") and w_seen.has(k.W(a, phase), b"fence"), 20,
                   what="the fence")
        assert [key for key in spy.keys() if not key.startswith(f"{k.root}/agent/{a}/")] == []  # no reward, nothing
        assert not any(p.startswith(b"forged") or p.startswith(b"late-forged") for _, p in w_seen.items)
    finally:
        for s in (mixed, nb, good, env):
            s.close()


def test_wrong_ca_no_certificate_no_tls_or_wrong_password_cannot_connect(secured):
    endpoint, secrets, _, other = secured
    a1, foreign = _bundle(secrets, "agent-1"), _bundle(other, "agent-1")
    port = endpoint.rsplit(":", 1)[1]
    usrpwd = {"transport/auth/usrpwd/user": "agent-1", "transport/auth/usrpwd/password": a1["password"]}
    ca_only = {**usrpwd, "transport/link/tls/root_ca_certificate_base64": tls._b64(a1["tls"]["ca"])}
    cases = {
        "another run's CA and certificate": _creds(a1, **foreign["tls"]),
        "this run's certificate, another CA to check the router": _creds(a1, ca=foreign["tls"]["ca"]),
        "the CA but no client certificate": ca_only,
        "no TLS configuration": usrpwd,
        "wrong password": _creds({**a1, "password": "wrong"}),
    }
    for what, extra in cases.items():
        with pytest.raises(Exception):
            _open(endpoint, extra, timeout_ms=1500).close()
            pytest.fail(f"{what}: the session opened")
    with pytest.raises(Exception):  # plain tcp/ on the TLS port
        _open(f"tcp/127.0.0.1:{port}", usrpwd, timeout_ms=1500).close()
    _open(endpoint, _creds(a1), timeout_ms=5000).close()  # the control: the right file gets in


def test_dnpg_agent_refuses_wrong_files_in_one_line(secured, tmp_path):
    endpoint, secrets, run_dir, other = secured
    a1, a2 = _bundle(secrets, "agent-1"), _bundle(secrets, "agent-2")
    mixed, foreign = tmp_path / "mixed.secret", tmp_path / "foreign.secret"
    mixed.write_text(json.dumps({**a1, "tls": {**a1["tls"], "cert": a2["tls"]["cert"], "key": a2["tls"]["key"]}}))
    foreign.write_text(json.dumps({**a1, "tls": _bundle(other, "agent-1")["tls"]}))  # right password, other CA
    base = [*DNPG, "agent", "--id", "1", "--connect", endpoint, "--run-dir", str(run_dir)]
    expect = {(str(mixed),): "the certificate is for agent-2, not agent-1",
              (str(secrets.secret("agent-2")),): "the file is agent-2's, not agent-1's",
              (str(foreign),): "cannot join the router at " + endpoint,
              (): "a tls/ endpoint needs the run's certificates"}
    for args, text in expect.items():
        p = subprocess.run(base + (["--secret", *args] if args else []), cwd=ROOT, capture_output=True, text=True,
                           timeout=120)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and text in lines[0] and "Traceback" not in p.stderr, p.stderr


def test_dnpg_run_tls_on_loopback_equals_sim(tmp_path):
    sets = ["--set", "train.rounds=4", "--set", "critic.T_c=20"]
    dnpg("run", "scenarios/path-1-1.toml", "--out", str(tmp_path / "run"), "--tls", "--quiet", *sets, timeout=300)
    dnpg("sim", "scenarios/path-1-1.toml", "--out", str(tmp_path / "sim"), "--quiet", *sets)
    run, sim = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("run", "sim"))
    assert run["mode"] == "distributed" and run["digests"] == sim["digests"]
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["router"].startswith("tls/127.0.0.1:") and (tmp_path / "run" / "secrets" / tls.ROUTER_TLS).exists()


def test_check_bundle_refuses_another_ca_key_or_garbage():
    from dnpg.errors import UserError
    mine, _ = tls.provision_tls(["agent-1"], RUN, ["h"])
    other, _ = tls.provision_tls(["agent-1"], RUN, ["h"])  # same names, another CA
    tls.check_bundle(mine["agent-1"], "agent-1", "f")
    for bad, text in [({"ca": other["agent-1"]["ca"]}, "not signed by the CA"),
                      ({"key": other["agent-1"]["key"]}, "not the key of"), ({"cert": "junk"}, "not a CA certificate")]:
        with pytest.raises(UserError, match=text):
            tls.check_bundle({**mine["agent-1"], **bad}, "agent-1", "f")
    with pytest.raises(UserError, match="for agent-1, not agent-2"):
        tls.check_bundle(mine["agent-1"], "agent-2", "f")
