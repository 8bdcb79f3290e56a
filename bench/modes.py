"""Serial against distributed: ``dnpg sim`` and ``dnpg run`` of the same scenario, seed and rounds, interleaved.

    python bench/modes.py [--scenario scenarios/path-3-2-1.toml] [--rounds 40] [--repeats 2] [--set k=v ...]
                          [--record off] [--sim-rounds 1000 [--reference TREE]]

Runs sim, run, sim, run, ... (``--repeats`` pairs) so that a change of load shows as a spread of both. The wall
time per round of each comes from its metrics rows, start-up excluded: (wall_s of the last row - wall_s of the
first row) / (rows - 1), i.e. rounds 1..K-1 as the coordinator clocked them. Prints one JSON object with every
run's figure, the medians and their ratio distributed / serial, and whether the digests of the two modes agree.
Both modes get the same ``--record`` (default off: ``dnpg run`` records by default, ``dnpg sim`` does not; the
recorder's cost is bench/recording.py's).

``--sim-rounds K``: also the whole wall time of ``dnpg sim`` for K rounds (start-up included, as a user waits for
it), and with ``--reference TREE`` the same command of another checkout of dnpg (e.g. the commit before a change:
``git worktree add /tmp/ref <commit>``) run from that tree, interleaved with this one's: their ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def per_round(run_dir: Path) -> float:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    if len(rows) < 2:
        raise RuntimeError(f"{run_dir}: {len(rows)} rows; need 2 or more")
    return (rows[-1]["wall_s"] - rows[0]["wall_s"]) / (len(rows) - 1)


def one(mode: str, scenario: str, out: Path, sets: list[str], record: str = "off", tree: Path = ROOT) -> dict:
    t0 = time.monotonic()
    env = {**os.environ, "PYTHONPATH": str(tree)}  # a reference tree's own code, with this venv's libraries
    p = subprocess.run([sys.executable, "-m", "dnpg.cli", mode, str(ROOT / scenario), "--out", str(out), "--quiet",
                        "--record", record, *[x for s in sets for x in ("--set", s)]], cwd=tree,
                       capture_output=True, text=True, timeout=3600, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"dnpg {mode} failed: {p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"mode": mode, "s_per_round": per_round(out), "wall_s": time.monotonic() - t0, "digests": s["digests"]}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/path-3-2-1.toml")
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--record", default="off", help="message log of both modes (off: the same work in both; "
                    "dnpg run records by default, what that costs is bench/recording.py's)")
    ap.add_argument("--sim-rounds", type=int, default=0, help="also time dnpg sim for this many rounds (whole run)")
    ap.add_argument("--reference", type=Path, default=None, help="a checkout of another dnpg to time beside it")
    a = ap.parse_args()
    sets = [f"train.rounds={a.rounds}", *a.sets]
    runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dnpg-modes-") as td:
        for r in range(a.repeats):
            for mode in ("sim", "run"):
                runs.append(one(mode, a.scenario, Path(td, f"{mode}-{r}"), sets, a.record))
        long: dict[str, list[float]] = {}
        if a.sim_rounds:
            trees = {"this": ROOT, **({"reference": a.reference.resolve()} if a.reference else {})}
            for r in range(a.repeats):
                for name, tree in trees.items():
                    got = one("sim", a.scenario, Path(td, f"long-{name}-{r}"), [f"train.rounds={a.sim_rounds}",
                                                                                *a.sets], a.record, tree)
                    long.setdefault(name, []).append(got["wall_s"])
    med = {m: statistics.median(x["s_per_round"] for x in runs if x["mode"] == m) for m in ("sim", "run")}
    same = all(x["digests"] == runs[0]["digests"] for x in runs)
    out = {"scenario": a.scenario, "rounds": a.rounds, "overrides": a.sets, "record": a.record,
           "runs": [{k: v for k, v in x.items() if k != "digests"} for x in runs],
           "serial_s_per_round": med["sim"], "distributed_s_per_round": med["run"],
           "ratio": med["run"] / med["sim"], "digests_equal": same}
    if long:
        out["sim_rounds"] = a.sim_rounds
        out["sim_wall_s"] = {k: {"runs": v, "median": statistics.median(v)} for k, v in long.items()}
        if "reference" in long:
            out["sim_reference"] = str(a.reference)
            out["sim_wall_ratio"] = statistics.median(long["this"]) / statistics.median(long["reference"])
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
