"""Helpers for processes on one host that must not import Zenoh (``dnpg run`` forks its children from a process
that never imports it): a free loopback port, waiting on a condition or an event with a deadline."""
from __future__ import annotations

import socket
import threading
import time
from typing import Callable

def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

def wait_until(pred: Callable[[], bool], timeout: float, interval: float = 0.005,
               what: str = "condition") -> None:
    """Poll ``pred`` every ``interval`` s until true; raise ``TimeoutError(what)`` after
    ``timeout`` s. ``pred`` is always checked once more at the deadline."""
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(min(interval, left))

def wait_event(event: threading.Event, timeout: float, what: str = "event") -> None:
    """``event.wait(timeout)`` that raises ``TimeoutError(what)`` instead of returning False."""
    if not event.wait(timeout):
        raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
