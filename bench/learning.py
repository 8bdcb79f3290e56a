"""Learning benchmark: DNPG with the built-in defaults, the paper's algorithm and the centralized baseline, JSON out.

    python bench/learning.py [--seeds 10] [--first-seed 0] [--jobs 2] [--scenarios path-1-1 path-3-2-1 FILE ...]
                             [--methods dnpg paper central] [--set section.key=value ...] [--runs DIR]

Every run is a real ``dnpg sim`` / ``dnpg baseline`` subprocess (``nice -n --nice``), ``--jobs`` at a time, on
the scenario file as it is (the shipped files carry no learning settings: every run gets the built-in defaults),
plus any --set. Methods:

* ``dnpg``: the built-in defaults, exploration included (actor.entropy, docs/learning.md);
* ``paper``: the same defaults with the exploration off (``actor.entropy = 0``): the paper's actor step;
* ``central``: ``dnpg baseline``, the centralized exact softmax PG (deterministic: one run per scenario).

Per scenario and method: the gap (J* - J_final)/(J* - J_initial) of every seed, their median and worst, J_final,
the wall time of every run, the gap after every 250 rounds, and ``target_met`` = worst gap <= 2% and median gap
<= 0.5% and every run under 120 s. While /tmp/dnpg-quiet exists (someone is benchmarking) no new run starts.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
QUIET = Path("/tmp/dnpg-quiet")
TARGET = {"worst_gap": 0.02, "median_gap": 0.005, "wall_s": 120.0}
PAPER = ["actor.entropy=0"]  # the paper's actor step (eq. 31): no exploration term


def _run(cmd: list[str], out: Path, nice: int, reuse_only: bool = False) -> dict:
    """One run in ``out``; a finished run there with the same command (--runs) is reused, not run again."""
    if (out / "summary.json").exists() and (out / "bench-cmd.json").exists() \
            and json.loads((out / "bench-cmd.json").read_text()) == cmd:
        s = json.loads((out / "summary.json").read_text())
        return {**s, "gap_at": _gap_at(out, s), "reused": True}
    if reuse_only:
        return {"error": f"{out.name}: not run (--reuse-only)"}
    if out.exists():
        shutil.rmtree(out)
    while QUIET.exists():  # the lead is benchmarking: start nothing new
        time.sleep(60)
    p = subprocess.run(["nice", "-n", str(nice), sys.executable, "-m", "dnpg.cli", *cmd, "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        return {"error": p.stderr.strip()[-500:]}
    (out / "bench-cmd.json").write_text(json.dumps(cmd))
    s = json.loads((out / "summary.json").read_text())
    s["gap_at"] = _gap_at(out, s)
    return s


def _gap_at(out: Path, s: dict, every: int = 250) -> dict:
    """The gap after every ``every`` rounds (from the J column of metrics.jsonl; J after round k is row k's)."""
    J0, Js = s.get("J_initial"), s.get("J_star")
    if J0 is None or Js is None or Js == J0:
        return {}
    got = {}
    for line in open(out / "metrics.jsonl"):
        r = json.loads(line)
        if (r["round"] + 1) % every == 0 and r.get("J") is not None:
            got[str(r["round"] + 1)] = (Js - r["J"]) / (Js - J0)
    return got


def _scenario_file(name: str) -> Path:
    f = Path(name)
    return f if f.suffix == ".toml" else ROOT / "scenarios" / f"{name}.toml"


def _entry(runs: list[dict], seeds: list[int]) -> dict:
    ok = [(s, r) for s, r in zip(seeds, runs) if "error" not in r and r.get("gap") is not None]
    gaps = [r["gap"] for _, r in ok]
    walls = [r["wall_s"] for _, r in ok]
    med, worst = (statistics.median(gaps), max(gaps)) if gaps else (None, None)
    return {
        "rounds": ok[0][1]["rounds"] if ok else None, "seeds": [s for s, _ in ok],
        "gaps": gaps, "median_gap": med, "worst_gap": worst,
        "J_final": [r["J_final"] for _, r in ok], "wall_s": walls, "max_wall_s": max(walls, default=None),
        "gap_at": [r.get("gap_at", {}) for _, r in ok],
        "errors": [r["error"] for r in runs if "error" in r],
        "reused": sum(1 for _, r in ok if r.get("reused")),
        "target_met": bool(gaps) and len(ok) == len(runs) and worst <= TARGET["worst_gap"]
        and med <= TARGET["median_gap"] and max(walls) < TARGET["wall_s"],
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--nice", type=int, default=15)
    ap.add_argument("--scenarios", nargs="+", default=["path-1-1", "path-3-2-1"],
                    help="shipped scenario names or scenario files")
    ap.add_argument("--methods", nargs="+", default=["dnpg", "paper", "central"], choices=["dnpg", "paper", "central"])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--runs", type=Path, default=None, help="keep the run directories here (default: a temporary "
                    "directory); a finished run with the same command is reused")
    ap.add_argument("--reuse-only", action="store_true", help="with --runs: start nothing, report the finished runs "
                    "(every other run counts as an error: target_met is false for its method)")
    a = ap.parse_args()
    extra = [x for s in a.sets for x in ("--set", s)]
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    t0 = time.monotonic()
    load0 = os.getloadavg()
    if a.runs:
        a.runs.mkdir(parents=True, exist_ok=True)
    with (contextlib.nullcontext(str(a.runs)) if a.runs else tempfile.TemporaryDirectory(prefix="dnpg-learn-")) as td:
        jobs = {}
        with ThreadPoolExecutor(a.jobs) as pool:
            for sc in a.scenarios if "central" in a.methods else []:  # first: one short run per scenario
                f = str(_scenario_file(sc))
                jobs[(sc, "central", 0)] = pool.submit(_run, ["baseline", f, *extra], Path(td, f"{Path(f).stem}-c"),
                                                       a.nice, a.reuse_only)
            for method in [m for m in a.methods if m != "central"]:  # then method by method, every scenario
                for sc in a.scenarios:
                    f = str(_scenario_file(sc))
                    for seed in seeds:
                        sets = [x for s in (PAPER if method == "paper" else []) for x in ("--set", s)]
                        cmd = ["sim", f, "--set", f"train.seed={seed}", *extra, *sets]
                        jobs[(sc, method, seed)] = pool.submit(_run, cmd, Path(td, f"{Path(f).stem}-{method}-{seed}"),
                                                               a.nice, a.reuse_only)
        res = {k: v.result() for k, v in jobs.items()}
    out: dict = {"seeds": seeds, "overrides": a.sets, "jobs": a.jobs, "target": TARGET, "wall_s": time.monotonic() - t0,
                 "load_average_start": load0, "load_average_end": os.getloadavg(), "scenarios": {}}
    for sc in a.scenarios:
        entry: dict = {}
        for method in a.methods:
            if method == "central":
                c = res[(sc, "central", 0)]
                entry["central"] = {**_entry([c], [0]), "seeds": "deterministic (one run)"}
            else:
                entry[method] = _entry([res[(sc, method, s)] for s in seeds], seeds)
        got = [r for (s, _, _), r in res.items() if s == sc and "error" not in r]
        entry["J_star"] = got[0].get("J_star") if got else None
        out["scenarios"][sc] = entry
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
