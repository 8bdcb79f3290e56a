"""Where a live agent's time goes: py-spy on one agent process of a real ``dnpg run``, summed by frame.

    python bench/profile_agent.py [--n 6] [--t-c 200] [--rounds 40] [--seconds 8] [--agent 1] [--role agent]
                                  [--native] [--top 25]

Starts ``dnpg run`` on the ring-N scenario of bench/consensus.py (J evaluated only at the start and the
end), waits until round 2 has a metrics row, then ``py-spy record --pid PID --threads -f raw`` for
``--seconds`` on agent ``--agent``. Every stack sample is attributed to its leaf frame (self time) and, per
thread, to the thread's total; idle frames (a thread waiting: ``Thread.run``/``wait``/``select`` leaves of
Zenoh's and Python's idle threads) are reported apart and left out of the busy sums. Prints JSON:
``{"threads": {name: {"samples", "busy"}}, "top_self": [[frame, share of busy samples], ...],
"top_inclusive": [...], "busy_share", "samples"}``. Needs py-spy (``pip install py-spy``).
"""
from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from consensus import scenario_for  # noqa: E402

IDLE = ("wait (threading.py", "run (threading.py", "_wait_for_tstate_lock", "select", "epoll_wait", "futex",
        "Thread.run", "sleep", "poll (", "_bootstrap_inner", "get (queue.py", "syscall (libc", "pthread_cond_wait",
        "sem_wait", "0x")  # native: futex waits (syscall) and unnamed libc frames (its wait loops)


def idle(frame: str) -> bool:
    return any(s in frame for s in IDLE)


def summarise(raw: Path, top: int) -> dict:
    self_t: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    threads: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    total = busy = 0
    for line in raw.read_text().splitlines():
        if not line.strip():
            continue
        stack, _, count = line.rpartition(" ")
        n = int(count)
        frames = stack.split(";")
        thread, frames = frames[0], frames[1:]
        leaf = frames[-1] if frames else "<empty>"
        total += n
        threads[thread]["samples"] += n
        if idle(leaf):
            continue
        busy += n
        threads[thread]["busy"] += n
        self_t[leaf] += n
        for f in set(frames):
            incl[f] += n
    share = lambda c: [[f, round(v / max(busy, 1), 4)] for f, v in c.most_common(top)]  # noqa: E731
    return {"samples": total, "busy_samples": busy, "busy_share": round(busy / max(total, 1), 4),
            "threads": {t: dict(c) for t, c in sorted(threads.items(), key=lambda kv: -kv[1]["samples"])},
            "top_self": share(self_t), "top_inclusive": share(incl)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--t-c", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--seconds", type=int, default=8)
    ap.add_argument("--agent", type=int, default=1)
    ap.add_argument("--role", default="agent", choices=["agent", "envserver", "coordinator"],
                    help="the process to profile (--agent picks among agents)")
    ap.add_argument("--rate", type=int, default=250)
    ap.add_argument("--native", action="store_true", help="py-spy --native (torch and Zenoh frames)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--set", action="append", default=[], help="extra scenario override for dnpg run")
    ap.add_argument("--scenario", default=None, help="a scenario file instead of the ring-N of bench/consensus.py "
                    "(its own T_c and evaluation settings)")
    a = ap.parse_args()
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    with tempfile.TemporaryDirectory(prefix="dnpg-profile-") as td:
        out = Path(td) / "run"
        if a.scenario:
            scen, sets = a.scenario, [f"train.rounds={a.rounds}", *a.set]
        else:
            scen = scenario_for(a.n, Path(td))[0]
            sets = [f"train.rounds={a.rounds}", f"critic.T_c={a.t_c}", "train.eval_every=1000000", *a.set]
        run = subprocess.Popen([sys.executable, "-m", "dnpg.cli", "run", str(scen), "--out", str(out), "--quiet",
                                "--record", "off",
                                *[x for s in sets for x in ("--set", s)]], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                rows = (out / "metrics.jsonl").read_text().count("\n") if (out / "metrics.jsonl").exists() else 0
                if rows >= 2 or run.poll() is not None:
                    break
                time.sleep(0.2)
            procs = json.loads((out / "processes.json").read_text())
            pid = next(p["pid"] for p in procs if p["role"] == a.role and (a.role != "agent" or p["id"] == a.agent))
            raw = Path(td) / "profile.txt"
            cmd = [spy, "record", "--pid", str(pid), "-d", str(max(1, round(a.seconds))), "-r", str(a.rate), "--threads",
                   "-f", "raw", "-o", str(raw)] + (["--native"] if a.native else ["--nonblocking"])
            got = subprocess.run(cmd, capture_output=True, text=True, timeout=a.seconds + 60)
            if got.returncode != 0:
                raise RuntimeError(f"py-spy failed ({got.returncode}): {got.stderr[-1500:]}")
            res = summarise(raw, a.top)
        finally:
            run.terminate()
            try:
                run.wait(30)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()
    res.update(scenario=a.scenario or f"ring-{a.n}", T_c=None if a.scenario else a.t_c, seconds=a.seconds,
               role=a.role, agent=a.agent if a.role == "agent" else None, native=a.native)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
