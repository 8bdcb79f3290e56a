"""Raw Zenoh synchronous ring consensus: the reference for the consensus benchmark.

    python bench/raw_ring.py --n 6 --steps 2000 --payload 3744

Starts a router (``python -m dnpg.net.router``) and n worker processes
(``bench/_ring_worker.py``, Zenoh clients of the router on 127.0.0.1). Worker i averages
its float64 vector with its two ring neighbours every step, exchanging raw little-endian
vectors with BLOCK congestion control. Prints one JSON object::

    {"n", "payload_bytes", "steps", "steps_per_s" (median over workers),
     "rss_mb": {"router", "worker_max"}, "wall_s", ...}

``run_raw_ring(n, steps, payload, timeout)`` returns the same dict (importable, e.g. by
``bench/consensus.py``). Every process started is killed by PID in a ``finally``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dnpg.net.router import child_env, spawn_router, stop_process, stop_processes  # noqa: E402
from dnpg.net.transport import free_port, wait_until  # noqa: E402

WORKER = Path(__file__).resolve().parent / "_ring_worker.py"


def _rss_mb(pid: int) -> float | None:
    try:
        return round(psutil.Process(pid).memory_info().rss / 2**20, 1)
    except psutil.Error:
        return None


def _cpu_s(pid: int) -> float:
    try:
        return sum(psutil.Process(pid).cpu_times()[:2])
    except psutil.Error:
        return 0.0


def run_raw_ring(n: int = 6, steps: int = 2000, payload: int = 3744,
                 timeout: float = 120.0, floor_scenario: Path | None = None,
                 floor_parts: tuple[str, ...] = (), drive: str = "main") -> dict:
    """Run the ring once; raise ``RuntimeError``/``TimeoutError`` on any failure. With ``floor_scenario`` (a
    scenario of n agents) every worker does a dnpg agent's unavoidable per-step work (bench/_ring_floor.py), or
    only the ``floor_parts`` of it (empty: all). ``drive``: who makes each step, the workers' main thread or the
    Zenoh thread whose sample completes it (``callback``, as a dnpg agent's node does)."""
    if n < 2:
        raise ValueError("n must be >= 2")
    run_id = uuid.uuid4().hex[:8]
    t_start = time.monotonic()
    workers: list[subprocess.Popen] = []
    router = None
    with tempfile.TemporaryDirectory(prefix="raw_ring_") as tmp:
        tmpdir = Path(tmp)
        logs = [open(tmpdir / "router.log", "wb")]
        try:
            for attempt in range(3):  # the free port may be taken before the router binds it
                endpoint = f"tcp/127.0.0.1:{free_port()}"
                try:
                    router = spawn_router(endpoint, tmpdir / "router.ready", log=logs[0])
                    router_cpu0 = _cpu_s(router.pid)  # its start-up excluded, the workers' connecting included
                    break
                except RuntimeError:
                    if attempt == 2:
                        raise
            outs = [tmpdir / f"worker-{i}.json" for i in range(n)]
            for i in range(n):
                logs.append(open(tmpdir / f"worker-{i}.log", "wb"))
                workers.append(subprocess.Popen(
                    [sys.executable, str(WORKER), "--i", str(i), "--n", str(n),
                     "--steps", str(steps), "--payload", str(payload), "--connect", endpoint,
                     "--run", run_id, "--timeout", str(timeout), "--out", str(outs[i]),
                     *(["--scenario", str(floor_scenario)] if floor_scenario else []),
                     *(["--parts", *floor_parts] if floor_scenario and floor_parts else []), "--drive", drive],
                    cwd=ROOT, env=child_env(), stdout=logs[-1], stderr=subprocess.STDOUT))

            def finished() -> bool:
                if any(w.poll() not in (None, 0) for w in workers):
                    return True  # fail fast on the first crash
                return all(w.poll() == 0 for w in workers)

            wait_until(finished, timeout + 10, interval=0.02, what="ring workers")
            router_rss, router_cpu = _rss_mb(router.pid), _cpu_s(router.pid) - router_cpu0
            bad = [i for i, w in enumerate(workers) if w.returncode not in (None, 0)]
            if bad:
                tail = (tmpdir / f"worker-{bad[0]}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"ring workers {bad} failed; worker {bad[0]} log:\n{tail}")
            results = [json.loads(p.read_text()) for p in outs]
        finally:
            stop_processes(workers)
            if router is not None:
                stop_process(router)
            for f in logs:
                f.close()
    rates = [r["steps_per_s"] for r in results]
    return {
        "n": n, "payload_bytes": payload * 8, "steps": steps, "drive": drive,
        "steps_per_s": statistics.median(rates),
        "steps_per_s_min": min(rates), "steps_per_s_max": max(rates),
        "rss_mb": {"router": router_rss,
                   "worker_max": round(max(r["rss_mb"] for r in results), 1)},
        "wall_s": round(time.monotonic() - t_start, 3),
        # Re-puts after a 0.5 s silence (messages are never lost with BLOCK; a busy machine
        # can delay them, mostly at step 0).
        "resends": sum(len(r["resends"]) for r in results),
        # CPU seconds per ring step: every worker's over its timed steps, the router's over the whole run (an
        # upper bound: it includes the start-up)
        "cpu_ms_per_step": {"workers": 1e3 * sum(r["cpu_s"] for r in results) / max(results[0]["timed_steps"], 1),
                            "router_upper_bound": 1e3 * router_cpu / max(results[0]["timed_steps"], 1)},
        "rejected": sum(r.get("rejected", 0) for r in results),
        "W_sha256": [r.get("W_sha256") for r in results],  # floor ring: every worker's final W_i
        # Ring averaging keeps the mean (n-1)/2 and shrinks the spread between workers.
        "consensus_spread": max(r["x_mean"] for r in results) - min(r["x_mean"] for r in results),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description="raw Zenoh ring consensus benchmark")
    ap.add_argument("--n", type=int, default=6, help="worker processes")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--payload", type=int, default=3744, help="float64 elements per vector")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds for the whole run")
    a = ap.parse_args()
    print(json.dumps(run_raw_ring(a.n, a.steps, a.payload, a.timeout)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
