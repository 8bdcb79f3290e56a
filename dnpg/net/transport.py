"""Zenoh transport helpers: loopback configs, session opening, waiting, and a small shell.

Every dnpg process talks through one Zenoh *router* (``dnpg/router.py``); all others are
Zenoh *clients* of it. The configs built here are loopback-only by construction of the
caller's endpoints (``tcp/127.0.0.1:PORT``), and they switch off multicast and gossip
scouting so that nothing is ever sent to a non-loopback address.

Facts that shape this module (eclipse-zenoh 1.10.2):

* Publishers default to congestion control DROP, which silently loses messages under load;
  :class:`Shell` declares every publisher with ``CongestionControl.BLOCK``.
* A process with callback subscribers that exits without ``session.close()`` hangs forever.
  :class:`Shell` closes in ``close()`` / ``__exit__`` and turns SIGINT/SIGTERM into a
  ``stop`` Event that the owner's main loop watches (never ``sys.exit`` in a callback).
* Clients reconnect to a restarted router by themselves: the connect retry settings in
  :func:`client_config` keep the back-off short (at most ``retry_max_ms``); subscribers,
  tokens and liveliness subscribers are re-declared by Zenoh on the new link. Puts made
  while the router is down are lost.
* Extra settings (``transport/auth/usrpwd``, ``access_control``, ...) go in through
  ``**extra_json5``: keys are Zenoh config paths, values are JSON-serialisable Python
  objects, e.g. ``client_config(eps, **{"transport/auth/usrpwd": {"user": "a",
  "password": "b"}})``.
"""
from __future__ import annotations

import json
import os
import signal
import threading
from typing import Any, Callable

import zenoh

from dnpg.net.local import free_port, wait_event, wait_until  # noqa: F401 (re-exported)

__all__ = [
    "free_port", "router_config", "client_config", "open_session", "wait_until",
    "wait_event", "Shell",
]

_log_initialised = False


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


SHM_POOL_MIN, SHM_POOL_MAX = 2 << 20, 16 << 20  # Zenoh's default pool is the maximum


def shm_pool_bytes(largest_message: int) -> int:
    """The shared-memory pool a process needs: room for 6 of its largest messages in flight, 2 to 16 MB."""
    return int(min(max(6 * largest_message, SHM_POOL_MIN), SHM_POOL_MAX))


def _common(cfg: zenoh.Config, mode: str, lease_ms: int | None, extra: dict[str, Any],
            shm_pool: int = SHM_POOL_MAX) -> None:
    _insert(cfg, "mode", mode)
    # No scouting at all: multicast would send to 224.0.0.224 on every interface, gossip
    # would let nodes learn each other's (possibly non-loopback) locators.
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "scouting/gossip/enabled", False)
    # Zenoh 1.x copies every message above 3 KB into a /dev/shm pool of its process (16 MB by default), and the
    # router maps every client's pool. SHM stays on (raw ring A/B: 0.9-2.1x the throughput of off);
    # DNPG_ZENOH_SHM=0 turns it off (memory-bound hosts).
    _insert(cfg, "transport/shared_memory/enabled", os.environ.get("DNPG_ZENOH_SHM", "1") != "0")
    # its own pool, sized from the problem (shm_pool_bytes): every process that receives from it maps it too
    _insert(cfg, "transport/shared_memory/transport_optimization/pool_size", int(shm_pool))
    if lease_ms is not None:
        # Frozen (SIGSTOP) peers are noticed only after this lease; a killed one at once.
        _insert(cfg, "transport/link/tx/lease", int(lease_ms))
    for key, value in extra.items():
        _insert(cfg, key, value)


def router_config(listen: list[str], *, lease_ms: int | None = None, shm_pool: int = SHM_POOL_MIN,
                  **extra_json5: Any) -> zenoh.Config:
    """Config for the router: mode "router", listen on ``listen``, connect to nobody.

    ``listen/exit_on_failure`` is true and the listen timeout 0, so opening fails at once
    when the port is taken instead of retrying in the background. ``scouting/delay`` is 0.
    """
    cfg = zenoh.Config()
    _insert(cfg, "listen/endpoints", list(listen))
    _insert(cfg, "listen/timeout_ms", 0)
    _insert(cfg, "listen/exit_on_failure", True)
    _insert(cfg, "connect/endpoints", [])
    # With scouting off there is nothing to wait for: the default 500 ms delay only slows
    # opening (measured: 0.50 s -> 0.002 s).
    _insert(cfg, "scouting/delay", 0)
    _common(cfg, "router", lease_ms, extra_json5, shm_pool)  # it forwards its clients' buffers, allocates none
    return cfg


def client_config(connect: list[str], *, lease_ms: int | None = None,
                  open_timeout_ms: int = 10_000, retry_max_ms: int = 1_000, shm_pool: int = SHM_POOL_MAX,
                  **extra_json5: Any) -> zenoh.Config:
    """Config for a client of the router at ``connect`` (e.g. ``["tcp/127.0.0.1:7447"]``).

    * ``connect/timeout_ms`` = ``open_timeout_ms``: ``open_session`` keeps trying for this
      long (the router may still be starting), then fails (``connect/exit_on_failure``).
    * ``connect/retry``: first retry after 100 ms, doubling up to ``retry_max_ms``; the
      same back-off drives reconnection after the router goes away.
    """
    cfg = zenoh.Config()
    _insert(cfg, "connect/endpoints", list(connect))
    _insert(cfg, "connect/timeout_ms", int(open_timeout_ms))
    _insert(cfg, "connect/exit_on_failure", True)
    _insert(cfg, "connect/retry", {"period_init_ms": 100, "period_max_ms": int(retry_max_ms),
                                   "period_increase_factor": 2})
    _insert(cfg, "listen/endpoints", [])
    _common(cfg, "client", lease_ms, extra_json5, shm_pool)
    return cfg


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    """Open a session. If ``RUST_LOG`` is set, Zenoh's own log goes to stdout at that level
    (e.g. ``RUST_LOG=zenoh::net::routing::interceptor=trace`` to debug access control)."""
    global _log_initialised
    if not _log_initialised:
        zenoh.try_init_log_from_env()
        _log_initialised = True
    return zenoh.open(cfg)


class Shell:
    """Owns one Zenoh session and everything declared on it.

    * ``publisher(key)`` declares (once, cached) a BLOCK publisher; ``put(key, payload)``
      uses it. ``express`` (default True) sends each message at once instead of batching:
      lower latency for the lock-step protocols dnpg runs.
    * ``subscribe(key, callback)`` declares a callback subscriber; ``callback(sample)`` runs
      on a Zenoh thread: keep it short, never call ``sys.exit`` in it.
    * ``token(key)`` declares a liveliness token; ``watch_liveliness(pattern, on_put,
      on_delete)`` reports (key, alive) with ``history=True`` (tokens already present too).
    * SIGINT/SIGTERM set ``self.stop`` (only when constructed in the main thread and
      ``handle_signals``); the previous handlers come back on ``close()``.
    * ``close()`` is idempotent; use the Shell as a context manager or in try/finally.
    """

    def __init__(self, cfg: zenoh.Config, *, handle_signals: bool = True,
                 express: bool = True) -> None:
        self.stop = threading.Event()
        self.express = express
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []  # subscribers and tokens, undeclared by close()
        self._closed = False
        self._old_handlers: dict[int, Any] = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            self.session = open_session(cfg)
        except BaseException:
            self._restore_signals()
            raise

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop.set()

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self._old_handlers.clear()

    # -- declarations --------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=self.express)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes | bytearray | str, attachment: bytes | None = None) -> None:
        if attachment is None:
            self.publisher(key).put(payload)
        else:
            self.publisher(key).put(payload, attachment=attachment)

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], Any]) -> zenoh.Subscriber:
        sub = self.session.declare_subscriber(key, callback)
        self._declared.append(sub)
        return sub

    def token(self, key: str) -> zenoh.LivelinessToken:
        tok = self.session.liveliness().declare_token(key)
        self._declared.append(tok)
        return tok

    def watch_liveliness(self, pattern: str, on_put: Callable[[str], Any] | None = None,
                         on_delete: Callable[[str], Any] | None = None) -> zenoh.Subscriber:
        def _cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.DELETE:
                if on_delete is not None:
                    on_delete(key)
            elif on_put is not None:
                on_put(key)

        sub = self.session.liveliness().declare_subscriber(pattern, _cb, history=True)
        self._declared.append(sub)
        return sub

    # -- teardown ------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            for obj in reversed(self._declared):
                try:
                    obj.undeclare()
                except Exception:  # already gone with a dead router: close() still runs
                    pass
            for pub in self._publishers.values():
                try:
                    pub.undeclare()
                except Exception:
                    pass
            self._declared.clear()
            self._publishers.clear()
        finally:
            try:
                self.session.close()
            finally:
                self._restore_signals()

    def __enter__(self) -> "Shell":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
