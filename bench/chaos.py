"""Chaos bench: random agent kills and restarts across several 3-2-1 runs (dnpg run --chaos SEED).

    python bench/chaos.py [--runs 4] [--kills 5] [--rounds 200] [--timeout 1200]

Each run kills a random live agent (SIGKILL) ``--kills`` times and restarts it 1-3 rounds later
(it resumes from its checkpoint). Prints JSON: per run whether it completed, lost and duplicated
rounds (metrics.jsonl against 0..K-1), kills and restarts done, rejoins from checkpoints, the worst
stall (stall_s: a round's time beyond the median of the previous 20) and the slowest round.
A run that does not finish within --timeout counts as a deadlock.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def one(seed: int, kills: int, rounds: int, timeout: float, out: Path) -> dict:
    cmd = [sys.executable, "-m", "dnpg.cli", "run", "scenarios/path-3-2-1.toml", "--out", str(out), "--quiet",
           "--set", f"train.rounds={rounds}", "--set", "critic.T_c=20", "--set", "runtime.resend_s=1.0",
           "--chaos", str(seed), "--chaos-kills", str(kills)]
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        code, deadlock = p.returncode, False
    except subprocess.TimeoutExpired:
        code, deadlock = None, True
    wall = time.monotonic() - t0
    rows = [json.loads(line) for line in open(out / "metrics.jsonl") if line.strip()] if (out / "metrics.jsonl").exists() else []
    seen = Counter(r["round"] for r in rows)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    ev = Counter(e["event"] for e in summary.get("process_events", []))
    faults = Counter(e["event"] for e in summary.get("faults", []))
    return {"seed": seed, "completed": code == 0, "exit": code, "deadlock": deadlock, "wall_s": round(wall, 1),
            "rounds": rounds, "lost_rounds": sum(1 for k in range(rounds) if seen[k] == 0),
            "duplicated_rounds": sum(1 for k, c in seen.items() if c > 1),
            "kills": ev["kill"], "restarts": ev["restart"], "rejoined_from_checkpoint": faults["resumed"],
            "resends": faults["resend"], "worst_stall_s": round(max((r.get("stall_s", 0) for r in rows), default=0), 3),
            "slowest_round_s": round(max((r.get("round_s", 0) for r in rows), default=0), 3),
            "gap_note": "T_c = 20 here: a robustness bench, not a learning one", "gap": summary.get("gap")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--timeout", type=float, default=1200)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="dnpg-chaos-") as tmp:
        runs = [one(seed, a.kills, a.rounds, a.timeout, Path(tmp) / f"run-{seed}") for seed in range(a.runs)]
    total = {k: sum(r[k] for r in runs) for k in ("kills", "restarts", "rejoined_from_checkpoint", "lost_rounds",
                                                   "duplicated_rounds")}
    print(json.dumps({"bench": "chaos", "runs": runs, "completed": sum(r["completed"] for r in runs),
                      "deadlocks": sum(r["deadlock"] for r in runs), **total,
                      "worst_stall_s": max(r["worst_stall_s"] for r in runs),
                      "slowest_round_s": max(r["slowest_round_s"] for r in runs)}, indent=1))


if __name__ == "__main__":
    main()
