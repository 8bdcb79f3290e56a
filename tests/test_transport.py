"""Zenoh transport layer: router process, pub/sub, liveliness, reconnection, raw ring.

Everything runs on 127.0.0.1 with scouting off; every process started here is stopped by
PID in a ``finally``/fixture and every session is closed. No bare sleeps: every wait is a
condition with a deadline.
"""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from dnpg.net.router import child_env, spawn_router, stop_process  # noqa: E402
from dnpg.net.transport import (Shell, client_config, free_port, router_config,  # noqa: E402
                            wait_event, wait_until)

pytestmark = pytest.mark.e2e


@pytest.fixture
def router(tmp_path):
    """A running router subprocess: yields (proc, endpoint, ready_file)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ready = tmp_path / "router.ready"
    proc = spawn_router(endpoint, ready)
    try:
        yield proc, endpoint, ready
    finally:
        stop_process(proc)


class Inbox:
    """Thread-safe list of received payloads (a subscriber callback appends)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[bytes] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append(sample.payload.to_bytes())

    def __contains__(self, item: bytes) -> bool:
        with self.lock:
            return item in self.items


def test_helpers():
    port = free_port()
    assert 1024 <= port < 65536
    cfg = client_config(["tcp/127.0.0.1:7447"], lease_ms=3000,
                        **{"transport/auth/usrpwd": {"user": "u", "password": "p"}})
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "u"
    assert json.loads(router_config(["tcp/127.0.0.1:7447"]).get_json("mode")) == "router"
    with pytest.raises(TimeoutError, match="never"):
        wait_until(lambda: False, 0.05, what="never")
    ev = threading.Event()
    with pytest.raises(TimeoutError):
        wait_event(ev, 0.01)


def test_router_pubsub_and_sigterm(router):
    proc, endpoint, ready = router
    info = json.loads(ready.read_text())
    assert info["pid"] == proc.pid and info["listen"] == endpoint
    inbox = Inbox()
    with Shell(client_config([endpoint]), handle_signals=False) as a, \
            Shell(client_config([endpoint]), handle_signals=False) as b:
        b.subscribe("test/pubsub", inbox)
        # The subscription may need a moment to reach the router: re-put until it arrives.
        wait_until(lambda: a.put("test/pubsub", b"hello") or b"hello" in inbox, 5,
                   interval=0.05, what="message through the router")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(5) == 0


def test_router_port_taken_exits_1(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(RuntimeError, match="exited with code 1"):
            spawn_router(endpoint, tmp_path / "r.ready", timeout=10)
    assert not (tmp_path / "r.ready").exists()


_TOKEN_CHILD = """
import sys, threading
from dnpg.net.transport import Shell, client_config
with Shell(client_config([sys.argv[1]])) as sh:
    sh.token(sys.argv[2])
    print("ready", flush=True)
    while not sh.stop.wait(0.5):
        pass
"""


def test_liveliness_delete_on_sigkill(router):
    _, endpoint, _ = router
    key = "test/alive/child"
    seen_put, seen_delete = threading.Event(), threading.Event()
    child = None
    with Shell(client_config([endpoint]), handle_signals=False) as obs:
        obs.watch_liveliness("test/alive/*", lambda k: seen_put.set(),
                             lambda k: seen_delete.set())
        try:
            child = subprocess.Popen([sys.executable, "-c", _TOKEN_CHILD, endpoint, key],
                                     cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL)
            wait_event(seen_put, 15, "liveliness PUT from the child")
            t = time.monotonic()
            child.send_signal(signal.SIGKILL)
            wait_event(seen_delete, 2, "liveliness DELETE after SIGKILL")
            assert time.monotonic() - t < 2
        finally:
            if child is not None:
                stop_process(child, grace=0)


def test_child_sigterm_closes_cleanly(router):
    """A Shell owner turns SIGTERM into its stop Event, closes the session and exits 0."""
    _, endpoint, _ = router
    seen_put = threading.Event()
    child = None
    with Shell(client_config([endpoint]), handle_signals=False) as obs:
        obs.watch_liveliness("test/term/*", lambda k: seen_put.set())
        try:
            child = subprocess.Popen([sys.executable, "-c", _TOKEN_CHILD, endpoint,
                                      "test/term/child"], cwd=ROOT, env=child_env(),
                                     stdout=subprocess.DEVNULL)
            wait_event(seen_put, 15, "liveliness PUT from the child")
            child.send_signal(signal.SIGTERM)
            assert child.wait(5) == 0
        finally:
            if child is not None:
                stop_process(child, grace=0)


def test_client_survives_router_restart(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ready = tmp_path / "router.ready"
    proc = spawn_router(endpoint, ready)
    inbox = Inbox()
    try:
        with Shell(client_config([endpoint]), handle_signals=False) as a, \
                Shell(client_config([endpoint]), handle_signals=False) as b:
            b.subscribe("test/restart", inbox)
            wait_until(lambda: a.put("test/restart", b"before") or b"before" in inbox, 5,
                       interval=0.05, what="message before the restart")
            proc.kill()
            proc.wait(5)
            proc = spawn_router(endpoint, ready)  # same port
            # Both clients reconnect by themselves and b's subscription is re-declared.
            wait_until(lambda: a.put("test/restart", b"after") or b"after" in inbox, 15,
                       interval=0.05, what="message after the router restart")
    finally:
        stop_process(proc)


def test_raw_ring_small():
    from raw_ring import run_raw_ring

    res = run_raw_ring(n=3, steps=50, payload=3744, timeout=30)
    assert res["n"] == 3 and res["steps"] == 50 and res["payload_bytes"] == 3744 * 8
    assert res["steps_per_s"] > 0
    assert res["consensus_spread"] < 1e-9  # ring averaging of 0, 1, 2 reaches 1 everywhere


def test_floor_ring_does_the_agents_work(tmp_path):
    """The floor ring's workers really decode, check and step: their final W_i equal the same
    critic steps recomputed in one process, bit for bit, and no honest message is rejected."""
    from _ring_floor import FloorRing
    from _ring_worker import Ring
    from consensus import scenario_for
    from raw_ring import run_raw_ring

    scen, size = scenario_for(3, tmp_path)
    steps = 25
    res = run_raw_ring(n=3, steps=steps, payload=size, timeout=60, floor_scenario=scen)
    assert res["rejected"] == 0 and res["steps_per_s"] > 0
    rings = [FloorRing(str(scen), i, 3, "again", Ring((i - 1) % 3, (i + 1) % 3)) for i in range(3)]
    W0 = rings[0].digest()
    for t in range(steps):
        Ws = [r.W.copy() for r in rings]
        dists = [r.ws.dist for r in rings]  # a bound on each W_j(t)'s distance from W(0): the same bits
        for r in rings:
            r.step({j: (Ws[j], dists[j]) for j in (r.ring.left, r.ring.right)})
    want = [r.digest() for r in rings]
    assert want[0] != W0
    assert res["W_sha256"] == want
