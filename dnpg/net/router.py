"""The dnpg router process: a Zenoh router hosted in this Python process.

    python -m dnpg.net.router --listen tcp/127.0.0.1:7447 (--dictionary F --acl F [--tls F] | --no-auth)
                              [--ready-file F] [--lease-ms MS]

Once the session is open (its listener is bound: opening fails at once if the port is
taken), the ready file is written atomically (temp file + ``os.replace``) with
``{"pid": ..., "listen": ..., "zid": ...}``. The process then blocks until SIGINT or
SIGTERM, closes the session and exits 0. A startup failure exits 1 (message on stderr).

Launcher side: :func:`spawn_router` starts this module as a subprocess and waits for the
ready file; :func:`stop_process` ends any child by PID (SIGTERM, then SIGKILL).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO, Any

from dnpg.net.transport import open_session, router_config, wait_until
from dnpg.store.atomic import atomic_write

ROOT = Path(__file__).resolve().parents[2]


def write_ready_file(path: str, info: dict[str, Any]) -> None:
    """Write ``info`` as JSON to ``path`` atomically: readers see nothing or all of it."""
    atomic_write(path, json.dumps(info))


def main(listen: str | list[str], ready_file: str | None = None, lease_ms: int | None = None,
         dictionary: str | None = None, acl: str | None = None, tls: str | None = None,
         no_auth: bool = False, **extra_json5: Any) -> int:
    """Run the router until SIGINT/SIGTERM, listening on one or more endpoints (other hosts:
    e.g. ``tcp/0.0.0.0:7447`` or an interface address). ``dictionary`` (``user:password`` lines) and
    ``acl`` (JSON, dnpg.security) turn on user/password authentication and access control: both are
    required unless ``no_auth`` (an open router). ``tls`` (secrets/router.tls.json, dnpg.net.tls): listen
    on ``tls/`` endpoints only, with the run's certificate, and require client certificates of the run's
    CA. ``extra_json5`` goes to :func:`router_config`."""
    from dnpg.errors import UserError
    from dnpg.net.security import router_auth
    from dnpg.threads import batch_scheduling
    batch_scheduling()  # as every process of a run (dnpg.threads), before the session
    from dnpg.net import tls as tlsmod
    listen = [listen] if isinstance(listen, str) else list(listen)
    try:
        from dnpg.net.endpoints import parse_endpoint
        for ep in listen:
            parse_endpoint(ep)
        tlsmod.check_endpoints(listen, tls is not None, "--listen")
        if tls is not None and no_auth:
            raise UserError("--tls needs the run's users: give --dictionary and --acl, not --no-auth")
        extra_json5 = {**router_auth(dictionary, acl, no_auth),
                       **(tlsmod.router_json5(tlsmod.read_router_tls(tls)) if tls is not None else {}), **extra_json5}
    except UserError as e:
        print(f"dnpg router: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = open_session(router_config(listen, lease_ms=lease_ms, **extra_json5))
        except Exception as exc:  # zenoh.ZError: port taken, bad endpoint, bad config
            print(f"dnpg router: cannot listen on {', '.join(listen)}: {exc}", file=sys.stderr)
            return 1
        try:
            if ready_file:
                write_ready_file(ready_file, {"pid": os.getpid(), "listen": listen[0], "endpoints": listen,
                                              "zid": str(session.zid())})
            # A signal handler runs in the main thread between bytecodes; waiting with a
            # timeout keeps it prompt on every platform.
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
        return 0
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def child_env() -> dict[str, str]:
    """The current environment with the project root on PYTHONPATH (for children that run
    ``-m dnpg...`` even when the package is not installed)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def spawn_router(listen: str, ready_file: str | Path, *, lease_ms: int | None = None,
                 log: IO[bytes] | int | None = subprocess.DEVNULL,
                 timeout: float = 15.0, dictionary: str | Path | None = None,
                 acl: str | Path | None = None, tls: str | Path | None = None) -> subprocess.Popen:
    """Start ``python -m dnpg.net.router`` and return once its ready file exists (without ``dictionary``
    and ``acl``: an open router, ``--no-auth``).

    Raises ``RuntimeError`` if it exits first, ``TimeoutError`` after ``timeout`` s; in
    both cases the child is already stopped. A stale ready file is removed first."""
    ready = Path(ready_file)
    ready.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "dnpg.net.router", "--listen", listen, "--ready-file", str(ready)]
    if lease_ms is not None:
        cmd += ["--lease-ms", str(lease_ms)]
    cmd += ["--dictionary", str(dictionary)] if dictionary is not None else []
    cmd += ["--acl", str(acl)] if acl is not None else []
    cmd += ["--tls", str(tls)] if tls is not None else []
    cmd += ["--no-auth"] if dictionary is None and acl is None else []  # tests and benches: open on purpose
    proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_until(lambda: ready.exists() or proc.poll() is not None, timeout,
                   interval=0.01, what=f"router ready file {ready}")
        if proc.poll() is not None:
            raise RuntimeError(f"router on {listen} exited with code {proc.returncode}")
    except BaseException:
        stop_process(proc)
        raise
    return proc


def stop_process(proc: subprocess.Popen, grace: float = 5.0) -> int | None:
    """SIGTERM ``proc`` (by PID), wait up to ``grace`` s, then SIGKILL. Returns its exit
    code (negative: killed by that signal). A no-op for a process that already exited."""
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGTERM)
            proc.wait(grace)
        except subprocess.TimeoutExpired:  # grace=0: SIGKILL at once
            proc.kill()
            proc.wait()
        except ProcessLookupError:
            proc.wait()
    return proc.returncode


def stop_processes(procs: list[subprocess.Popen], grace: float = 5.0) -> None:
    """SIGTERM every process at once, give them ``grace`` s together, SIGKILL the rest."""
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
    try:
        wait_until(lambda: all(p.poll() is not None for p in procs), grace, interval=0.02,
                   what="processes to exit")
    except TimeoutError:
        pass
    for p in procs:
        stop_process(p, grace=0)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m dnpg.net.router", description=__doc__.splitlines()[0])
    ap.add_argument("--listen", action="append", default=None, help="Zenoh listen endpoint (repeatable)")
    ap.add_argument("--ready-file", default=None, help="JSON file written once listening")
    ap.add_argument("--lease-ms", type=int, default=None, help="transport/link/tx/lease")
    ap.add_argument("--dictionary", default=None, help="user:password file (turns on authentication)")
    ap.add_argument("--acl", default=None, help="access_control JSON (dnpg.net.security)")
    ap.add_argument("--tls", default=None, help="router.tls.json (dnpg.net.tls): tls/ endpoints, mutual TLS")
    ap.add_argument("--no-auth", action="store_true", help="an open router: no authentication, no ACL")
    a = ap.parse_args()
    sys.exit(main(a.listen or ["tcp/127.0.0.1:7447"], a.ready_file, a.lease_ms, a.dictionary, a.acl, a.tls,
                  a.no_auth))
