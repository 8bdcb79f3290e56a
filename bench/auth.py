"""What authentication + access control cost: the same ``dnpg run`` with and without them, interleaved.

    python bench/auth.py [--scenario scenarios/path-1-1.toml] [--rounds 10] [--t-c 100] [--pairs 3]

Runs ``dnpg run`` alternately with auth + ACL (the default) and with ``--no-auth`` (open router),
``--pairs`` times each, same seed. Per run: the coordinator's wall time from round 0 to the summary
(``summary.json`` wall_s: start-up excluded) and consensus steps/s = rounds * T_c / sum of the rounds'
critic time (slowest agent, metrics.jsonl). Reported: medians per mode and the cost ``1 - auth/open``
of steps/s, plus whether every run's digests agree. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DNPG = [sys.executable, "-m", "dnpg.cli"]


def one(scenario: str, rounds: int, t_c: int, auth: bool, out: Path) -> dict:
    cmd = [*DNPG, "run", scenario, "--out", str(out), "--set", f"train.rounds={rounds}", "--set", f"critic.T_c={t_c}",
           "--set", f"train.eval_every={10**6}", "--quiet"] + ([] if auth else ["--no-auth"])
    t0 = time.monotonic()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=1800)
    total = time.monotonic() - t0
    s = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    critic = sum(r["critic_s"] for r in rows)
    return {"auth": auth, "wall_s": s["wall_s"], "total_s": total, "steps_s": rounds * t_c / critic,
            "digests": s["digests"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/path-1-1.toml")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--t-c", type=int, default=100)
    ap.add_argument("--pairs", type=int, default=3)
    a = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in range(a.pairs):
            for auth in ((True, False) if p % 2 == 0 else (False, True)):
                runs.append(one(a.scenario, a.rounds, a.t_c, auth, Path(tmp) / f"{p}-{auth}"))
    med = {}
    for auth in (True, False):
        rs = [r for r in runs if r["auth"] == auth]
        med["auth" if auth else "open"] = {k: statistics.median(r[k] for r in rs) for k in ("wall_s", "total_s", "steps_s")}
    print(json.dumps({
        "scenario": a.scenario, "rounds": a.rounds, "T_c": a.t_c, "pairs": a.pairs,
        "median": med,
        "steps_s_cost": 1 - med["auth"]["steps_s"] / med["open"]["steps_s"],
        "wall_cost": med["auth"]["wall_s"] / med["open"]["wall_s"] - 1,
        "digests_equal": all(r["digests"] == runs[0]["digests"] for r in runs),
        "runs": [{k: v for k, v in r.items() if k != "digests"} for r in runs],
    }, indent=1))


if __name__ == "__main__":
    main()
