"""Scale: dnpg with N = 6, 12, 24, 48 agent processes against a raw Zenoh ring at the same N.

    python bench/scale.py [--n 6 12 24 48] [--rounds 3] [--out FILE]

For each N, in the same run: (1) the raw ring of bench/raw_ring.py (N worker processes, the payload
of dnpg's W_i at that N); (2) ``dnpg run`` of the 3-2-1 network with N robots (bench/consensus.py's
scenario: starts b1 b2 b3 repeated, ring topology), a few rounds of a small T_c, J estimated only at
the start and the end (Monte Carlo with ``train.mc_episodes`` episodes once N >= 12: the world is
too large to enumerate). dnpg steps/s = T_c / critic time of a round (median over rounds >= 1),
round time = median gap between metrics rows. While the run goes on, every process of
processes.json is sampled: RSS, USS and PSS (psutil memory_full_info; torch's shared libraries
dominate RSS, PSS splits shared pages between the processes mapping them), CPU seconds and threads,
reported per role (agents: max and median). If available memory drops under --min-free-gib the run
is interrupted (SIGINT, the launcher stops every child) and the result says so. Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from dnpg.threads import limit_env  # noqa: E402

limit_env()  # the raw ring workers get the same one-thread environment as dnpg's children

from consensus import scenario_for  # noqa: E402
from raw_ring import run_raw_ring  # noqa: E402

T_C = {6: 50, 12: 30, 24: 20, 48: 10}
RAW_STEPS = {6: 1000, 12: 300, 24: 100, 48: 40}
MB = 2 ** 20


class Sampler(threading.Thread):
    """Samples every process of RUN_DIR/processes.json every ``period`` s; watches free memory."""

    def __init__(self, run_dir: Path, min_free: float, on_low_memory, period: float = 2.0):
        super().__init__(daemon=True)
        self.run_dir, self.min_free, self.on_low, self.period = run_dir, min_free, on_low_memory, period
        self.stop = threading.Event()
        self.peak: dict[tuple[str, int], dict] = {}
        self.min_available_gib = float("inf")
        self.total_pss_mb = 0.0
        self.low_memory = False

    def run(self) -> None:
        while not self.stop.wait(self.period):
            avail = psutil.virtual_memory().available / 2 ** 30
            self.min_available_gib = min(self.min_available_gib, avail)
            if avail < self.min_free and not self.low_memory:
                self.low_memory = True
                self.on_low()
            try:
                procs = json.loads((self.run_dir / "processes.json").read_text())
            except (OSError, ValueError):
                continue
            total = 0.0
            for p in procs:
                try:
                    pr = psutil.Process(p["pid"])
                    m, cpu, th = pr.memory_full_info(), pr.cpu_times(), pr.num_threads()
                except psutil.Error:
                    continue
                total += m.pss / MB
                cur = {"rss": m.rss / MB, "uss": m.uss / MB, "pss": m.pss / MB,
                       "cpu_s": cpu.user + cpu.system, "threads": th}
                old = self.peak.setdefault((p["role"], p["id"]), cur)
                for k, v in cur.items():
                    old[k] = max(old[k], v)
            self.total_pss_mb = max(self.total_pss_mb, total)

    def by_role(self) -> dict:
        out: dict[str, dict] = {}
        roles = sorted({r for r, _ in self.peak})
        for role in roles:
            rows = [v for (r, _), v in self.peak.items() if r == role]
            d = {f"{k}_max": round(max(x[k] for x in rows), 1) for k in ("rss", "uss", "pss", "cpu_s", "threads")}
            if len(rows) > 1:
                d.update({f"{k}_median": round(statistics.median(x[k] for x in rows), 1) for k in ("rss", "uss", "pss")})
                d["count"] = len(rows)
            out[role] = d
        return out


def run_dnpg(n: int, rounds: int, t_c: int, mc_episodes: int, tmp: Path, min_free: float) -> dict:
    scen, size = scenario_for(n, tmp)
    out = tmp / f"run-{n}"
    cmd = [sys.executable, "-m", "dnpg.cli", "run", str(scen), "--out", str(out), "--quiet",
           "--record", "off", "--set", f"train.rounds={rounds}", "--set", f"critic.T_c={t_c}",
           "--set", "train.eval_every=1000000", "--set", f"train.mc_episodes={mc_episodes}",
           "--set", "runtime.start_timeout_s=600",
           "--set", "runtime.round_timeout_s=1200", "--set", "runtime.step_timeout_s=300"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = Sampler(out, min_free, lambda: proc.send_signal(signal.SIGINT))
    sampler.start()
    try:
        stdout, stderr = proc.communicate(timeout=3600)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
        sampler.stop.set()
        sampler.join()
    res = {"payload_floats": size, "T_c": t_c, "rounds": rounds, "mc_episodes": mc_episodes,
           "wall_s": round(time.monotonic() - t0, 1), "exit": proc.returncode, "memory": sampler.by_role(),
           "total_pss_mb": round(sampler.total_pss_mb, 1), "min_available_gib": round(sampler.min_available_gib, 2),
           "aborted_low_memory": sampler.low_memory}
    if proc.returncode != 0:
        res["error"] = stderr.strip().splitlines()[-1:] if stderr.strip() else ["no stderr"]
        return res
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    rates = [t_c / r["critic_s"] for r in rows[1:] if r.get("critic_s")]
    gaps = [b["wall_s"] - a["wall_s"] for a, b in zip(rows, rows[1:])]
    summary = json.loads((out / "summary.json").read_text())
    res.update({"steps_per_s": statistics.median(rates) if rates else None,
                "round_s": statistics.median(gaps) if gaps else None,
                "first_row_s": rows[0]["wall_s"] if rows else None, "rows": len(rows),
                "J_final": summary["J_final"], "J_final_half_width": summary.get("J_final_half_width")})
    return res


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12, 24, 48])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mc-episodes", type=int, default=200)
    ap.add_argument("--min-free-gib", type=float, default=4.0)
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    a = ap.parse_args()
    res: dict = {"machine": {"cpus": os.cpu_count(), "mem_gib": round(psutil.virtual_memory().total / 2 ** 30, 1)},
                 "zenoh_shm": os.environ.get("DNPG_ZENOH_SHM", "1") != "0", "n": {}}
    with tempfile.TemporaryDirectory(prefix="dnpg-scale-") as td:
        for n in a.n:
            _, size = scenario_for(n, Path(td))
            t_c, steps = T_C.get(n, 10), RAW_STEPS.get(n, 40)
            try:
                raw = run_raw_ring(n=n, steps=steps, payload=size, timeout=900)
            except (RuntimeError, TimeoutError) as e:
                raw = {"error": str(e)[-500:], "steps_per_s": None}
            dn = run_dnpg(n, a.rounds, t_c, a.mc_episodes, Path(td), a.min_free_gib)
            ratio = (dn.get("steps_per_s") / raw["steps_per_s"]
                     if dn.get("steps_per_s") and raw.get("steps_per_s") else None)
            res["n"][str(n)] = {"raw_steps_per_s": raw.get("steps_per_s"), "dnpg_steps_per_s": dn.get("steps_per_s"),
                                "ratio": ratio, "round_s": dn.get("round_s"), "payload_bytes": size * 8,
                                "raw": {k: raw.get(k) for k in ("steps", "steps_per_s_min", "steps_per_s_max",
                                                               "rss_mb", "wall_s", "error") if k in raw},
                                "dnpg": dn}
            print(json.dumps({n: res["n"][str(n)]}), file=sys.stderr, flush=True)
            if dn.get("aborted_low_memory"):
                break
    text = json.dumps(res, indent=2)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
