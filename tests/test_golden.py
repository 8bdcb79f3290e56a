"""The numbers of four reference configurations, bit for bit: any restructuring, speed-up or new option that
changes what Algorithm 1 computes with the settings pinned in tests/golden/*.toml fails here.

tests/golden/digests.json was written by ``dnpg sim`` on the compiled kernels of dnpg.kernels (issue 24: a fixed
operation order, the same bits on every x86-64 CPU; tests/test_portable.py runs these configurations on the lowest
and the other CPU paths); a change that is meant to change these numbers must say so and rewrite the file in the
same commit.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.e2e import dnpg

GOLDEN = Path(__file__).resolve().parent / "golden"
EXPECTED = json.loads((GOLDEN / "digests.json").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_serial_run_reproduces_the_golden_digests(tmp_path, name):
    """dnpg sim of a golden configuration: every agent's theta and W digest, J of every round, J_final."""
    out = tmp_path / name
    dnpg("sim", str(GOLDEN / f"{name}.toml"), "--out", str(out), "--quiet")
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    want = EXPECTED[name]
    assert summary["digests"] == want["digests"]
    assert [r["J"] for r in rows] == want["J"]
    assert summary["J_final"] == want["J_final"]
