"""The in-memory bus of serial mode: Zenoh-like key expressions, FIFO delivery, real codec.

Payloads are whatever the caller publishes (message objects, or their encoded bytes when
serial mode runs with the wire codec). Delivery is a single FIFO queue: deterministic, and the cores do not
depend on arrival order anyway (mixing sums in sorted neighbour order).
"""
from __future__ import annotations

from collections import deque
from functools import lru_cache
from typing import Callable


@lru_cache(maxsize=4096)
def _split(expr: str) -> tuple[str, ...]:
    return tuple(expr.split("/"))


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression match for ``*`` (one chunk) and ``**`` (zero or more chunks)."""
    return _match(_split(expr), _split(key))


@lru_cache(maxsize=65536)
def _match(e: tuple[str, ...], k: tuple[str, ...]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (e[0] == "*" or e[0] == k[0]) and _match(e[1:], k[1:])


class Bus:
    def __init__(self) -> None:
        self.subs: list[tuple[str, Callable[[str, bytes], None]]] = []
        self.queue: deque[tuple[str, bytes]] = deque()
        self.taps: list[Callable[[str, bytes], None]] = []  # see everything (recorder, counters)
        self.held: set[str] = set()  # keys delivered only when nothing else is left (a replay's round clock)
        self.later: deque[tuple[str, bytes]] = deque()
        self.count = 0
        self._routes: dict[str, list[Callable[[str, bytes], None]]] = {}

    def subscribe(self, expr: str, handler: Callable[[str, bytes], None]) -> None:
        self.subs.append((expr, handler))
        self._routes.clear()

    def handlers(self, key: str) -> list[Callable[[str, bytes], None]]:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = [h for e, h in self.subs if key_matches(e, key)]
        return route

    def publish(self, key: str, payload: bytes) -> None:
        (self.later if key in self.held else self.queue).append((key, payload))

    def run(self, until: Callable[[], bool] = lambda: False) -> None:
        """Deliver until the queue is empty or ``until()`` holds (held keys: once the rest is delivered)."""
        while (self.queue or self.later) and not until():
            key, payload = (self.queue or self.later).popleft()
            self.count += 1
            for tap in self.taps:
                tap(key, payload)
            for handler in self.handlers(key):
                handler(key, payload)
