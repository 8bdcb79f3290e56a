"""The compact-malloc rule of dnpg.threads: glibc's defaults for small W_i, a fixed mmap threshold and two arenas
for large ones (N = 48: W_i 1.8 MB), DNPG_MALLOC=0/1 to decide by hand; and that the settings reach a child."""
from __future__ import annotations

import os
import subprocess
import sys

from dnpg import threads


def test_rule_follows_the_size_of_W(monkeypatch):
    monkeypatch.delenv("DNPG_MALLOC", raising=False)
    assert not threads.compact_malloc_wanted(46080)  # the shipped 3-2-1: W_i 46 KB
    assert not threads.compact_malloc_wanted(threads.COMPACT_MALLOC_MIN_BYTES - 8)
    assert threads.compact_malloc_wanted(threads.COMPACT_MALLOC_MIN_BYTES)
    assert threads.compact_malloc_wanted(1787904)  # N = 48
    monkeypatch.setenv("DNPG_MALLOC", "0")
    assert not threads.compact_malloc_wanted(1787904)
    monkeypatch.setenv("DNPG_MALLOC", "1")
    assert threads.compact_malloc_wanted(8)


def test_applied_settings_reach_spawned_children(monkeypatch):
    monkeypatch.delenv("DNPG_MALLOC", raising=False)
    for k in threads.MALLOC_ENV:
        monkeypatch.delenv(k, raising=False)
    assert not threads.compact_malloc(46080) and not any(k in os.environ for k in threads.MALLOC_ENV)
    assert threads.compact_malloc(1787904)  # mallopt in this process, the variables for its children
    out = subprocess.run([sys.executable, "-c", "import os; print(os.environ['MALLOC_MMAP_THRESHOLD_'], "
                          "os.environ['MALLOC_ARENA_MAX'])"], capture_output=True, text=True, check=True).stdout
    assert out.split() == [threads.MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"], threads.MALLOC_ENV["MALLOC_ARENA_MAX"]]
