"""Consensus throughput: dnpg's critic-step loop against a raw Zenoh ring, side by side.

    python bench/consensus.py [--n 6 12] [--steps 2000] [--rounds 6] [--t-c 200] [--repeat 2] [--floor-parts]
                              [--no-auth-too] [--tls-too] [--dashboard-too]
    python bench/consensus.py --pool RESULT.json ...   # several benches' dnpg runs together
    python bench/consensus.py --auth-pairs K [--n 6 12]   # dnpg with / without auth + ACL, alternately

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
dnpg's own glue costs. The rings are timed from the end of step 0 (their start skew left out), each
worker's steps/s the median over workers; dnpg's steps/s is measured alike: (T_c - 1) / ``steps_s`` of a round
(the median agent's critic from the end of its step 0 to its last step, median over rounds, round 0 excluded),
from the agents' reports. ``dnpg_critic_s_steps_per_s`` is T_c / the slowest agent's critic_s instead (from the
reward that starts its critic: the round's start skew included, 2-7% at N = 12). dnpg / raw is against the mean
of the two raw runs; with ``--repeat R`` dnpg and the floor run alternately (floor, dnpg, floor, ..., floor), and
dnpg / floor is the median over the dnpg runs of each against the mean of the floor runs beside it (the machine's
load changes within minutes). RSS of every process is sampled while the run goes on. Prints one JSON object.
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

from _host import host  # noqa: E402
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


def run_dnpg(n: int, rounds: int, t_c: int, tmp: Path, extra: tuple[str, ...] = (), rep: int = 0) -> dict:
    scen, size = scenario_for(n, tmp)
    out = tmp / ("-".join([f"run-{n}", *(x.strip("-") for x in extra), *([f"r{rep}"] if rep else [])]))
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
    steady = [(t_c - 1) / r["steps_s"] for r in rows[1:] if r.get("steps_s")]
    return {"steps_per_s": statistics.median(rates), "steady_steps_per_s": statistics.median(steady) if steady else None,
            "rounds": rounds, "T_c": t_c, "payload_floats": size,
            "wall_s": time.monotonic() - t0, "rss_mb": {k: round(v, 1) for k, v in peaks.items()},
            "cpu_ms_per_step": cpu_per_step(cpu, t_c), **({"dashboard_sse": sse} if sse else {})}


def pool(files: list[str]) -> int:
    """``--pool FILE...``: the dnpg runs of several results together, per N: every dnpg run's ratio to the floor runs
    beside it, their median and range, and each bench's dnpg / raw."""
    per: dict[str, dict] = {}
    for f in files:
        for n, r in json.loads(Path(f).read_text()).items():
            e = per.setdefault(n, {"files": 0, "dnpg_vs_floor_runs": [], "dnpg_over_raw": []})
            e["files"] += 1
            e["dnpg_vs_floor_runs"] += r["dnpg_vs_floor_runs"]
            e["dnpg_over_raw"].append(r["ratio"])
    for e in per.values():
        runs = e["dnpg_vs_floor_runs"]
        e.update(runs=len(runs), dnpg_vs_floor_median=statistics.median(runs), dnpg_vs_floor_min=min(runs),
                 dnpg_vs_floor_max=max(runs))
    print(json.dumps(per, indent=2))
    return 0


def auth_pairs(ns: list[int], pairs: int, rounds: int, t_c: int) -> int:
    """``--auth-pairs K``: no rings; per N, ``dnpg run`` with its default authentication and ACL and with
    ``--no-auth``, alternately, K times each: the steady steps/s of each, no-auth / auth of each pair, their median
    (what auth + ACL cost the consensus loop; the floor ring has neither)."""
    res = {}
    with tempfile.TemporaryDirectory(prefix="dnpg-bench-") as td:
        for n in ns:
            auth, plain = [], []
            for rep in range(pairs):
                auth.append(run_dnpg(n, rounds, t_c, Path(td), rep=2 * rep + 1)["steady_steps_per_s"])
                plain.append(run_dnpg(n, rounds, t_c, Path(td), ("--no-auth",), rep=2 * rep + 2)["steady_steps_per_s"])
            ratios = [b / a for a, b in zip(auth, plain)]
            res[str(n)] = {"host": host(), "auth_steps_per_s": auth, "no_auth_steps_per_s": plain,
                           "no_auth_over_auth": ratios,
                           "median_no_auth_over_auth": statistics.median(ratios)}
    print(json.dumps(res, indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pool", nargs="+", metavar="RESULT", help="no bench: the dnpg runs of these results together")
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12])
    ap.add_argument("--steps", type=int, default=2000, help="raw ring steps")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--t-c", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=2, help="dnpg and the floor ring, alternately, this many times each "
                    "(dnpg / floor: the median of each dnpg run against the floor runs beside it)")
    ap.add_argument("--drive", choices=["callback", "main"], default="callback",
                    help="the rings' steps made by the receiving Zenoh thread, as dnpg's agents make theirs (default), "
                         "or handed to each worker's main thread (the rings before 2026-12-22)")
    ap.add_argument("--no-auth-too", action="store_true", help="also run dnpg without authentication / ACL")
    ap.add_argument("--auth-pairs", type=int, metavar="K", help="no rings: dnpg with and without authentication / "
                    "ACL (--no-auth), alternately K times each per N")
    ap.add_argument("--tls-too", action="store_true", help="also run dnpg over TLS (dnpg run --tls)")
    ap.add_argument("--dashboard-too", action="store_true", help="also run dnpg with its dashboard open "
                    "(dnpg run --dashboard and an SSE client reading it)")
    ap.add_argument("--floor-parts", action="store_true", help="also the floor ring with only the codec and "
                    "only the critic step")
    a = ap.parse_args()
    if a.pool:
        return pool(a.pool)
    if a.auth_pairs:
        return auth_pairs(a.n, a.auth_pairs, a.rounds, a.t_c)
    res = {}
    with tempfile.TemporaryDirectory(prefix="dnpg-bench-") as td:
        for n in a.n:
            scen, size = scenario_for(n, Path(td))
            raw1 = run_raw_ring(n=n, steps=a.steps, payload=size, drive=a.drive)
            dns, floors = [], []
            for rep in range(a.repeat):  # floor, dnpg, floor, dnpg, ..., floor: each dnpg between two floors
                floors.append(run_raw_ring(n=n, steps=a.steps, payload=size, floor_scenario=scen, drive=a.drive))
                dns.append(run_dnpg(n, a.rounds, a.t_c, Path(td), rep=rep))
            floors.append(run_raw_ring(n=n, steps=a.steps, payload=size, floor_scenario=scen, drive=a.drive))
            dn = dns[len(dns) // 2]
            tls = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--tls",)) if a.tls_too else None
            board = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--dashboard", "--dashboard-port", "0")) \
                if a.dashboard_too else None
            raw2 = run_raw_ring(n=n, steps=a.steps, payload=size, drive=a.drive)
            raw = (raw1["steps_per_s"] + raw2["steps_per_s"]) / 2
            fl = [f["steps_per_s"] for f in floors]
            beside = [(fl[k] + fl[k + 1]) / 2 for k in range(len(dns))]  # the floor runs before and after dnpg run k
            floor = statistics.median(fl)
            steady = [d["steady_steps_per_s"] for d in dns]
            vs_floor = [d / b for d, b in zip(steady, beside)]
            res[str(n)] = {"host": host(), "drive": a.drive, "raw_steps_per_s": raw,
                           "raw_runs_steps_per_s": [raw1["steps_per_s"], raw2["steps_per_s"]],
                           "raw_cpu_ms_per_step": raw1["cpu_ms_per_step"],
                           # like the rings (timed from the end of step 0, the median worker): the T_c - 1 steps after
                           # step 0 of the median agent (steps_s); critic_s-based: the slowest agent from its start
                           "dnpg_steps_per_s": statistics.median(steady), "dnpg_runs_steps_per_s": steady,
                           "dnpg_critic_s_steps_per_s": [d["steps_per_s"] for d in dns],
                           "ratio": statistics.median(steady) / raw,
                           "floor_steps_per_s": floor, "floor_runs_steps_per_s": fl, "floor_ratio": floor / raw,
                           "floor_cpu_ms_per_step": floors[0]["cpu_ms_per_step"],
                           "dnpg_vs_floor": statistics.median(vs_floor), "dnpg_vs_floor_runs": vs_floor,
                           "dnpg_critic_s_vs_floor": statistics.median(d["steps_per_s"] / b
                                                                       for d, b in zip(dns, beside)),
                           "floor_rss_mb": floors[0]["rss_mb"], "floor_rejected": sum(f["rejected"] for f in floors),
                           "payload_bytes": size * 8, "dnpg_rss_mb": dn["rss_mb"], "raw_rss_mb": raw1["rss_mb"],
                           "dnpg": dn}
            if a.floor_parts:
                for part in ("codec", "step"):
                    got = run_raw_ring(n=n, steps=a.steps, payload=size, floor_scenario=scen, floor_parts=(part,),
                                       drive=a.drive)
                    res[str(n)][f"floor_{part}_only_steps_per_s"] = got["steps_per_s"]
                    res[str(n)][f"floor_{part}_only_ratio"] = got["steps_per_s"] / raw
            if tls is not None:
                res[str(n)].update(dnpg_tls_steps_per_s=tls["steady_steps_per_s"], ratio_tls=tls["steady_steps_per_s"] / raw,
                                   tls_vs_tcp=tls["steady_steps_per_s"] / dn["steady_steps_per_s"], dnpg_tls=tls)
            if board is not None:
                res[str(n)].update(dnpg_dashboard_steps_per_s=board["steady_steps_per_s"], ratio_dashboard=board["steady_steps_per_s"] / raw,
                                   dashboard_vs_plain=board["steady_steps_per_s"] / dn["steady_steps_per_s"], dnpg_dashboard=board)
            if a.no_auth_too:
                na = run_dnpg(n, a.rounds, a.t_c, Path(td), ("--no-auth",))
                res[str(n)].update(dnpg_no_auth_steps_per_s=na["steady_steps_per_s"], ratio_no_auth=na["steady_steps_per_s"] / raw)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
