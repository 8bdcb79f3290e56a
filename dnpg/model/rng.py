"""Deterministic RNG streams: one numpy Generator per (seed, role, purpose, round, ...).

Any process can regenerate exactly the draws of any other (a restarted envserver, the
serial reference), because a stream depends only on its tags, never on call history.
"""
from __future__ import annotations

import hashlib

import numpy as np


def _tag(x: object) -> int:
    if isinstance(x, int) and x >= 0:
        return x
    return int.from_bytes(hashlib.sha256(repr(x).encode()).digest()[:8], "little")


def stream(seed: int, *tags: object) -> np.random.Generator:
    """Generator for ``(seed, *tags)``; e.g. ``stream(seed, "env", "critic", k)``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=tuple(_tag(t) for t in tags))))
