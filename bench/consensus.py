"""Consensus throughput: dnpg's critic-step loop against a raw Zenoh ring, side by side.

    python bench/consensus.py [--n 6 12] [--steps 2000] [--rounds 6] [--t-c 200] [--floor-parts] [--no-auth-too]
                              [--tls-too] [--dashboard-too]

For each N, interleaved so that a change of load shows as a spread of the raw figures: (1) the raw ring
of bench/raw_ring.py (N processes, each publishes its vector and waits for both neighbours' step-t
vectors) with the payload of dnpg's W_i at that N; (2) a real ``dnpg run`` with N agent processes,
the ring topology and T_c critic steps per round (J is evaluated only at the start and the end);
(3) the raw ring again; (4) the *floor* ring (bench/_ring_floor.py): the raw ring's processes doing,
per step, the work no dnpg agent can skip -- decode and check both W_j(t) with dnpg's codec, their range
check, the critic step of agent.steps.CriticStep, the encoding of W_i(t+1) -- and nothing of the
agent's protocol state machine; with ``--floor-parts`` (5, 6) the floor with only its codec, only its
critic step; with ``--no-auth-too`` (7) the same ``dnpg run --no-auth`` (what authentication and access
control cost); with ``--tls-too`` (2b, right after (2)) the same ``dnpg run --tls`` (every link TLS
with a per-run CA and client certificates: what encryption costs on top of auth + ACL); with ``--dashboard-too``
(2c) the same ``dnpg run --dashboard`` with an SSE client reading its page's events (what watching costs). floor / raw is what the stack (the kernels, the codec, the checks) costs; dnpg / floor is what
dnpg's own glue costs. dnpg's steps/s is T_c / critic time of a round (median
over rounds, round 0 excluded), read from the agents' reports; the ratio is against the mean of
the two raw runs. RSS of every process is sampled while the run goes on. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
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

from raw_ring import run_raw_ring  # noqa: E402


def scenario_for(n: int, tmp: Path) -> tuple[Path, int]:
    """The paper's 3-2-1 network with n robots (starts b1 b2 b3 repeated); returns (file, |W_i|).

    A throughput bench: the feature map is pinned to ``onehot`` (d = 6n + 3), the payload its history was measured
    with; the built-in ``auto`` would pick ``onehot-centered`` up to n = 24 (larger W_i) and ``onehot`` at 48."""
    starts = [["b1", "b2", "b3"][k % 3] for k in range(n)]
    text = f"""[env]
nodes = ["b1", "b2", "b3", "c1", "c2", "d"]
edges = [["b1", "c1"], ["b2", "c1"], ["b2", "c2"], ["b3", "c2"], ["c1", "d"], ["c2", "d"]]
destination = "d"
starts = {json.dumps(starts)}
[model]
features = "onehot"
[topology]
kind = "ring"
"""
    path = tmp / f"ring-{n}.toml"
    path.write_text(text)
    m, d = 16, n * 6 + 3
    return path, n * m * d


def _rows(run_dir: Path) -> int:
    try:
        return (run_dir / "metrics.jsonl").read_bytes().count(b"\n")
    except OSError:
        return 0


def sample_rss(run_dir: Path, stop: threading.Event, peaks: dict, cpu: dict | None = None, rounds: int = 0) -> None:
    """Peak RSS / PSS / USS per role; with ``cpu``, every process's CPU seconds when the first row is written and
    at the last sample before the last row (``rounds``), and the rows then: CPU per consensus step, start-up and
    the final evaluation excluded."""
    while not stop.wait(0.25 if cpu is not None else 0.5):
        try:
            procs = json.loads((run_dir / "processes.json").read_text())
        except (OSError, ValueError):
            continue
        rows = _rows(run_dir)
        for p in procs:
            try:  # RSS counts the shared torch/Zenoh pages in full; PSS shares them out, USS leaves them out
                proc = psutil.Process(p["pid"])
                m = proc.memory_full_info()
                c = sum(proc.cpu_times()[:2])
            except psutil.Error:
                continue
            for name, v in (("", m.rss), ("pss:", m.pss), ("uss:", m.uss)):
                key = name + p["role"]
                peaks[key] = max(peaks.get(key, 0.0), v / 2**20)
            if cpu is not None and 1 <= rows < rounds:
                start = cpu.setdefault("start", {})
                start.setdefault(p["pid"], (rows, c, p["role"]))
                cpu.setdefault("end", {})[p["pid"]] = (rows, c, p["role"])


def cpu_per_step(cpu: dict, t_c: int) -> dict:
    """CPU ms per consensus step by role (sum over its processes), between the first row and the last sample."""
    out: dict[str, float] = {}
    for pid, (r1, c1, role) in cpu.get("end", {}).items():
        r0, c0, _ = cpu["start"][pid]
        if r1 > r0:
            out[role] = out.get(role, 0.0) + 1e3 * (c1 - c0) / ((r1 - r0) * t_c)
    return {k: round(v, 3) for k, v in sorted(out.items())}


def run_dnpg(n: int, rounds: int, t_c: int, tmp: Path, extra: tuple[str, ...] = ()) -> dict:
    scen, size = scenario_for(n, tmp)
    out = tmp / ("-".join([f"run-{n}", *(x.strip("-") for x in extra)]))
    stop, peaks, cpu, sse = threading.Event(), {}, {}, {}
    th = threading.Thread(target=sample_rss, args=(out, stop, peaks, cpu, rounds), daemon=True)
    th.start()
    if "--dashboard" in extra:  # --dashboard-too: a page open on the run's dashboard (bench/_dashboard_client.py)
        from _dashboard_client import watch
        threading.Thread(target=watch, args=(out, stop, sse), daemon=True).start()
    t0 = time.monotonic()
    try:
        p = subprocess.run([sys.executable, "-m", "dnpg.cli", "run", str(scen), "--out", str(out), "--quiet",
                            "--set", f"train.rounds={rounds}", "--set", f"critic.T_c={t_c}",
                            "--set", "train.eval_every=1000000", "--record", "off", *extra], cwd=ROOT,
                           capture_output=True, text=True, timeout=1800)
    finally:
        stop.set()
        th.join()
    if p.returncode != 0:
        raise RuntimeError(f"dnpg run failed: {p.stderr[-2000:]}")
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    rates = [t_c / r["critic_s"] for r in rows[1:] if r.get("critic_s")]
    return {"steps_per_s": statistics.median(rates), "rounds": rounds, "T_c": t_c, "payload_floats": size,
            "wall_s": time.monotonic() - t0, "rss_mb": {k: round(v, 1) for k, v in peaks.items()},
            "cpu_ms_per_step": cpu_per_step(cpu, t_c), **({"dashboard_sse": sse} if sse else {})}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12])
    ap.add_argument("--steps", type=int, default=2000, help="raw ring steps")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--t-c", type=int, default=200)
    ap.add_argument("--drive", choices=["callback", "main"], default="callback",
                    help="the rings' steps made by the receiving Zenoh thread, as dnpg's agents make theirs (default), "
                         "or handed to each worker's main thread (the rings before 2026-12-22)")
    ap.add_argument("--no-auth-too", action="store_true", help="also run dnpg without authentication / ACL")
    ap.add_argument("--tls-too", action="store_true", help="also run dnpg over TLS (dnpg run --tls)")
    ap.add_argument("--dashboard-too", action="store_true", help="also run dnpg with its dashboard open "
                    "(dnpg run --dashboard and an SSE client reading it)")
    ap.add_argument("--floor-parts", action="store_true", help="also the floor ring with only the codec and "
                    "only the critic step")
    a = ap.parse_args()
    res = {}
    with tempfile.TemporaryDirectory(prefix="dnpg-bench-") as td:
        for n in a.n:
            scen, size = scenario_for(n, Path(td))
            raw1 = run_raw_ring(n=n, steps=a.steps, payload=size, drive=a.drive)
            dn = run_dnpg(n, a.rounds, a.t_c, Path(td))
            tls = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--tls",)) if a.tls_too else None
            board = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--dashboard", "--dashboard-port", "0")) \
                if a.dashboard_too else None
            raw2 = run_raw_ring(n=n, steps=a.steps, payload=size, drive=a.drive)
            floor = run_raw_ring(n=n, steps=a.steps, payload=size, floor_scenario=scen, drive=a.drive)
            raw = (raw1["steps_per_s"] + raw2["steps_per_s"]) / 2
            res[str(n)] = {"drive": a.drive, "raw_steps_per_s": raw,
                           "raw_runs_steps_per_s": [raw1["steps_per_s"], raw2["steps_per_s"]],
                           "raw_cpu_ms_per_step": raw1["cpu_ms_per_step"],
                           "dnpg_steps_per_s": dn["steps_per_s"], "ratio": dn["steps_per_s"] / raw,
                           "floor_steps_per_s": floor["steps_per_s"], "floor_ratio": floor["steps_per_s"] / raw,
                           "dnpg_vs_floor": dn["steps_per_s"] / floor["steps_per_s"],
                           "floor_rss_mb": floor["rss_mb"], "floor_rejected": floor["rejected"],
                           "payload_bytes": size * 8, "dnpg_rss_mb": dn["rss_mb"], "raw_rss_mb": raw1["rss_mb"],
                           "dnpg": dn}
            if a.floor_parts:
                for part in ("codec", "step"):
                    got = run_raw_ring(n=n, steps=a.steps, payload=size, floor_scenario=scen, floor_parts=(part,),
                                       drive=a.drive)
                    res[str(n)][f"floor_{part}_only_steps_per_s"] = got["steps_per_s"]
                    res[str(n)][f"floor_{part}_only_ratio"] = got["steps_per_s"] / raw
            if tls is not None:
                res[str(n)].update(dnpg_tls_steps_per_s=tls["steps_per_s"], ratio_tls=tls["steps_per_s"] / raw,
                                   tls_vs_tcp=tls["steps_per_s"] / dn["steps_per_s"], dnpg_tls=tls)
            if board is not None:
                res[str(n)].update(dnpg_dashboard_steps_per_s=board["steps_per_s"], ratio_dashboard=board["steps_per_s"] / raw,
                                   dashboard_vs_plain=board["steps_per_s"] / dn["steps_per_s"], dnpg_dashboard=board)
            if a.no_auth_too:
                na = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--no-auth",))
                res[str(n)].update(dnpg_no_auth_steps_per_s=na["steps_per_s"], ratio_no_auth=na["steps_per_s"] / raw)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
