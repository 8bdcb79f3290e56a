"""Learning benchmark: DNPG (both actor estimators) and the centralized baseline, JSON out.

    python bench/learning.py [--seeds 5] [--jobs 2] [--scenarios path-1-1 path-3-2-1]
                             [--estimators baseline paper] [--set section.key=value ...]

Every run is a real ``dnpg sim`` / ``dnpg baseline`` subprocess with the scenario file's own
defaults (plus any --set), ``--jobs`` at a time. Reports per scenario and estimator the gap
(J* - J_final)/(J* - J_initial) of every seed, their median, J_final and wall time, and the
baseline's gap and wall time; ``target_met`` is median gap <= 5% and every run under 120 s.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(cmd: list[str], out: Path) -> dict:
    p = subprocess.run([sys.executable, "-m", "dnpg.cli", *cmd, "--out", str(out), "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        return {"error": p.stderr.strip()[-500:]}
    s = json.loads((out / "summary.json").read_text())
    s["gap_at"] = _gap_at(out, s)
    return s


def _gap_at(out: Path, s: dict) -> dict:
    """The gap after every 500 rounds (from the J column of metrics.jsonl; J after round k is row k's)."""
    J0, Js = s.get("J_initial"), s.get("J_star")
    if J0 is None or Js is None or Js == J0:
        return {}
    got = {}
    for line in open(out / "metrics.jsonl"):
        r = json.loads(line)
        if (r["round"] + 1) % 500 == 0 and r.get("J") is not None:
            got[str(r["round"] + 1)] = (Js - r["J"]) / (Js - J0)
    return got


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scenarios", nargs="+", default=["path-1-1", "path-3-2-1"])
    ap.add_argument("--estimators", nargs="+", default=["baseline", "paper"])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    extra = [x for s in a.sets for x in ("--set", s)]
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="dnpg-learn-") as td:
        jobs = {}
        with ThreadPoolExecutor(a.jobs) as pool:
            for sc in a.scenarios:
                f = f"scenarios/{sc}.toml"
                jobs[(sc, "central", 0)] = pool.submit(_run, ["baseline", f, *extra], Path(td, f"{sc}-central"))
                for est in a.estimators:
                    for seed in range(a.seeds):
                        cmd = ["sim", f, "--set", f"train.seed={seed}", "--set", f"actor.estimator={est}", *extra]
                        jobs[(sc, est, seed)] = pool.submit(_run, cmd, Path(td, f"{sc}-{est}-{seed}"))
        res = {k: v.result() for k, v in jobs.items()}
    out: dict = {"seeds": a.seeds, "overrides": a.sets, "wall_s": time.monotonic() - t0, "scenarios": {}}
    for sc in a.scenarios:
        c = res[(sc, "central", 0)]
        entry = {"J_star": c.get("J_star"), "centralized": {k: c.get(k) for k in ("gap", "J_final", "wall_s", "rounds")}}
        for est in a.estimators:
            runs = [res[(sc, est, s)] for s in range(a.seeds)]
            ok = [r for r in runs if "error" not in r]
            gaps = [r["gap"] for r in ok]
            walls = [r["wall_s"] for r in ok]
            entry[est] = {
                "rounds": ok[0]["rounds"] if ok else None,
                "gaps": gaps, "median_gap": statistics.median(gaps) if gaps else None,
                "J_final": [r["J_final"] for r in ok], "wall_s": walls, "max_wall_s": max(walls, default=None),
                "gap_at": [r.get("gap_at", {}) for r in ok],
                "errors": [r["error"] for r in runs if "error" in r],
                "target_met": bool(gaps) and len(ok) == len(runs) and statistics.median(gaps) <= 0.05
                and max(walls) < 120,
            }
        out["scenarios"][sc] = entry
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
