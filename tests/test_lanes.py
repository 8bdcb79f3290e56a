"""The 4-lane vector sums (dnpg.kernels.lanes) are the kernels' fixed order, bit for bit: lane l sums the terms of
index l mod 4 in index order, the last d mod 4 terms go into lane 0, then (s0 + s1) + (s2 + s3). The reference
below is that order in plain Python floats (IEEE doubles, no contraction), so any other packing, lane or
association -- what a vectoriser is free to choose when fast-math is on -- fails on some of these shapes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dnpg.kernels import critic as kc

SHAPES = [(1, 1, 1), (2, 3, 2), (3, 5, 7), (2, 6, 9), (1, 4, 4), (3, 2, 3), (6, 16, 60), (4, 7, 61), (5, 9, 13)]


def _fixed(terms) -> float:
    """The fixed-order sum of ``terms`` (a list of floats)."""
    s = [0.0, 0.0, 0.0, 0.0]
    n4 = len(terms) // 4
    for c in range(n4):
        for lane in range(4):
            s[lane] += terms[4 * c + lane]
    for k in range(4 * n4, len(terms)):
        s[0] += terms[k]
    return (s[0] + s[1]) + (s[2] + s[3])


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, np.float64).view(np.int64), np.asarray(b, np.float64).view(np.int64))


@pytest.mark.parametrize("N,m,d", SHAPES)
def test_the_pre_activations_are_the_fixed_order_dot_products(N, m, d):
    """Four rows at a time, then two, then one: every W_q . x_j and W_q . x'_j as the scalar order computes it."""
    rng = np.random.default_rng(N * 1000 + m * 10 + d)
    own = rng.standard_normal(N * m * d) * np.exp(rng.uniform(-20, 20, N * m * d))  # magnitudes that expose order
    x, x2 = rng.standard_normal((N, d)), rng.standard_normal((N, d))
    pre, pre2 = np.full(N * m, np.nan), np.full(N * m, np.nan)
    kc._pre_pass(own, x, x2, pre, pre2, m, d)
    W = own.reshape(N * m, d).tolist()
    want = [_fixed([w * xe for w, xe in zip(W[q], x[q // m].tolist())]) for q in range(N * m)]
    want2 = [_fixed([w * xe for w, xe in zip(W[q], x2[q // m].tolist())]) for q in range(N * m)]
    assert _same(pre, want) and _same(pre2, want2)


@pytest.mark.parametrize("N,m,d", SHAPES)
def test_the_range_check_is_the_fixed_order_block_distance(N, m, d):
    """ball_distance (two blocks at a time, an odd last one alone) = max_j sqrt of block j's fixed-order sum of
    squares; a NaN or an inf in any block, the last one included, fails every radius test."""
    rng = np.random.default_rng(N * 7 + m * 3 + d)
    n = N * m * d
    W0 = rng.standard_normal(n)
    w = W0 + rng.standard_normal(n) * np.exp(rng.uniform(-20, 5, n))
    blk = n // N
    diff = (w - W0).tolist()
    want = max(math.sqrt(_fixed([e * e for e in diff[j * blk:(j + 1) * blk]])) for j in range(N))
    got = kc.ball_distance(w, W0, N)
    assert _same(got, want)
    for bad in (math.nan, math.inf):
        for at in (0, n - 1, (N - 1) * blk):
            v = w.copy()
            v[at] = bad
            assert not kc.ball_distance(v, W0, N) <= 1e300


def test_the_kernel_cache_is_keyed_by_every_kernel_source(tmp_path, monkeypatch):
    """A change to any file of dnpg/kernels (a helper another file's kernel inlines, say) moves the cache: numba
    alone would keep the old machine code of every kernel whose own file did not change."""
    import shutil
    from pathlib import Path

    from dnpg.kernels import jit
    src = Path(jit.__file__).resolve().parent
    tree = tmp_path / "kernels"
    tree.mkdir()
    for f in src.glob("*.py"):
        shutil.copy(f, tree / f.name)
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    first = jit.cache_dir(tree)
    assert first.startswith(str(tree / "__pycache__")) and jit.cache_dir(tree) == first
    (tree / "lanes.py").write_text((tree / "lanes.py").read_text() + "\n# another helper\n")
    assert jit.cache_dir(tree) != first
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert jit.cache_dir(tree).startswith(str(tmp_path / "elsewhere"))
