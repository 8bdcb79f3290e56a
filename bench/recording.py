"""What the message recorder costs: consensus steps/s with and without it, in the same run.

    python bench/recording.py [--scenario scenarios/path-3-2-1.toml] [--t-c 100] [--phase 40]
                              [--cycles 2] [--modes sample all] [--sim-rounds 20]

Distributed: one ``dnpg run --record off`` (J evaluated only at the start, ``train.eval_every`` huge)
runs for the whole benchmark; this script attaches a standalone recorder
(``dnpg recorder --connect ... --run-dir ... --out FILE``) for ``--phase`` rounds at a time and
detaches it (SIGTERM) for the next ``--phase`` rounds: off, sample, off, all, off, sample, ... The
steps/s of a round is T_c / critic time (the slowest agent's, from metrics.jsonl, as in
bench/consensus.py); rounds during the recorder's start-up or shut-down, plus one round on each
side, are discarded. Reported per state: median steps/s over its rounds and the cost
``1 - on/off`` against the median of the off rounds; and, robust to other load on the machine, the CPU
time of every process of the run (agents, envserver, coordinator, router, + the recorder) per consensus
step, with ``cpu_cost = on/off - 1`` (``--modes null``: a plain subscriber that drops
every sample, i.e. what the extra Zenoh fan-out alone costs). Serial: wall time of ``dnpg sim`` with
``--record off | sample | all`` (each once, same seed). Prints one JSON object.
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
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parent.parent
DNPG = [sys.executable, "-m", "dnpg.cli"]


def rows(run_dir: Path) -> list[dict]:
    try:
        with open(run_dir / "metrics.jsonl") as f:
            return [json.loads(line) for line in f if line.strip()]
    except (OSError, ValueError):
        return []


def n_rows(run_dir: Path) -> int:
    return len(rows(run_dir))


def wait(pred, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"dnpg run exited ({proc.returncode}) while waiting for {what}: "
                               f"{proc.stderr.read()[-1500:] if proc.stderr else ''}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


def cpu_s(pids: list[int]) -> float:
    """user + system CPU seconds of these processes so far (exited ones count 0)."""
    total = 0.0
    for pid in pids:
        try:
            ct = psutil.Process(pid).cpu_times()
            total += ct.user + ct.system
        except psutil.Error:
            pass
    return total


def distributed(scenario: str, t_c: int, phase: int, cycles: int, modes: list[str], td: Path) -> dict:
    run_dir = td / "run"
    proc = subprocess.Popen([*DNPG, "run", scenario, "--out", str(run_dir), "--quiet", "--record", "off",
                             "--set", "train.rounds=1000000", "--set", f"critic.T_c={t_c}",
                             "--set", "train.eval_every=1000000"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    state_of: dict[int, str] = {}  # round -> off | null | sample | all | skip
    cpu: dict[str, list[tuple[float, int]]] = {}  # state -> [(CPU s of every process of the run, steps)]
    recorder_logs: list[dict] = []

    def mark(upto: int, state: str) -> None:
        for k in range(len(state_of), upto):
            state_of[k] = state

    def settle() -> None:  # let the round in progress finish, and skip it
        r = n_rows(run_dir)
        wait(lambda: n_rows(run_dir) >= r + 1, 600, "a round", proc)
        mark(n_rows(run_dir), "skip")

    def measure(state: str, extra: list[int]) -> None:
        pids = _pids(run_dir) + extra
        r0, c0 = n_rows(run_dir), cpu_s(pids)
        wait(lambda: n_rows(run_dir) >= r0 + phase, 600, f"a phase ({state})", proc)
        r1, c1 = n_rows(run_dir), cpu_s(pids)
        mark(r1, state)
        cpu.setdefault(state, []).append((c1 - c0, (r1 - r0) * t_c))

    try:
        wait(lambda: n_rows(run_dir) >= 2, 300, "the first rounds", proc)  # round 0 is warm-up
        info = json.loads((run_dir / "run.json").read_text())
        secret = run_dir / "secrets" / "recorder.secret"  # dnpg run provisions it (auth + ACL are on by default)
        mark(n_rows(run_dir), "skip")
        for i, mode in enumerate([m for _ in range(cycles) for m in modes]):
            measure("off", [])
            ready = td / f"rec-{i}.ready"
            out = td / f"rec-{i}.mcap"
            if mode == "null":  # the floor: a Zenoh client that subscribes to everything and drops it
                cmd = [sys.executable, __file__, "--null-subscriber", info["router"], f"dnpg/v1/{info['run']}/**",
                       str(ready), str(secret)]
            else:
                cmd = [*DNPG, "recorder", "--connect", info["router"], "--run-dir", str(run_dir), "--run", info["run"],
                       "--record", mode, "--every", "10", "--ready-file", str(ready), "--out", str(out),
                       *(["--secret", str(secret)] if secret.exists() else [])]  # the run's recorder credentials
            rec = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            try:
                wait(lambda: ready.exists(), 120, "the recorder", proc)
                settle()  # start-up and the round in progress
                measure(mode, [rec.pid])
            finally:
                rec.send_signal(signal.SIGTERM)
                try:
                    _, err = rec.communicate(timeout=60)
                except subprocess.TimeoutExpired:
                    rec.kill()
                    _, err = rec.communicate()
            settle()  # shut-down and the round in progress
            size = out.stat().st_size if out.exists() else 0
            recorder_logs.append({"mode": mode, "file_mb": round(size / 2**20, 2), "exit": rec.returncode,
                                  "log": err.strip().splitlines()[-1][-240:] if err.strip() else ""})
        measure("off", [])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        for p in _pids(run_dir):
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
    rates: dict[str, list[float]] = {}
    for r in rows(run_dir):
        st = state_of.get(r["round"], "skip")
        if st != "skip" and r.get("critic_s"):
            rates.setdefault(st, []).append(t_c / r["critic_s"])

    def cpu_per_step(state: str) -> float:  # ms of CPU (all processes of the run) per consensus step
        return 1e3 * sum(c for c, _ in cpu[state]) / sum(n for _, n in cpu[state])

    off, off_cpu = statistics.median(rates["off"]), cpu_per_step("off")
    res = {"T_c": t_c, "phase_rounds": phase, "cycles": cycles,
           "off": {"steps_per_s": round(off, 1), "rounds": len(rates["off"]), "cpu_ms_per_step": round(off_cpu, 3)}}
    for mode in modes:
        on, on_cpu = statistics.median(rates[mode]), cpu_per_step(mode)
        res[mode] = {"steps_per_s": round(on, 1), "rounds": len(rates[mode]), "cost": round(1 - on / off, 4),
                     "cpu_ms_per_step": round(on_cpu, 3), "cpu_cost": round(on_cpu / off_cpu - 1, 4)}
    res["recorders"] = recorder_logs
    return res


def _pids(run_dir: Path) -> list[int]:
    try:
        return [p["pid"] for p in json.loads((run_dir / "processes.json").read_text())]
    except (OSError, ValueError):
        return []


def serial(scenario: str, rounds: int, t_c: int, td: Path) -> dict:
    out = {}
    for mode in ("off", "sample", "all"):
        d = td / f"sim-{mode}"
        t0 = time.monotonic()
        subprocess.run([*DNPG, "sim", scenario, "--out", str(d), "--quiet", "--record", mode,
                        "--set", f"train.rounds={rounds}", "--set", f"critic.T_c={t_c}",
                        "--set", "train.eval_every=1000000"], cwd=ROOT, check=True, capture_output=True)
        s = json.loads((d / "summary.json").read_text())
        log = d / "messages.mcap"
        out[mode] = {"wall_s": round(s["wall_s"], 3), "process_s": round(time.monotonic() - t0, 2),
                     "file_mb": round(log.stat().st_size / 2**20, 2) if log.exists() else 0}
    for mode in ("sample", "all"):
        out[mode]["cost"] = round(out[mode]["wall_s"] / out["off"]["wall_s"] - 1, 4)
        out[mode]["mb_per_1000_rounds"] = round(1000 * out[mode]["file_mb"] / rounds, 1)  # MiB; round 0 and the
        # last rounds keep their theta vectors, so a short run over-states it a little
    out["rounds"], out["T_c"] = rounds, t_c
    return out


def null_subscriber(endpoint: str, expr: str, ready: str, secret: str) -> int:
    sys.path.insert(0, str(ROOT))
    from dnpg.net.router import write_ready_file
    from dnpg.net.security import client_auth
    from dnpg.net.transport import Shell, client_config
    count = [0]
    auth = client_auth(secret) if os.path.exists(secret) else {}
    with Shell(client_config([endpoint], **auth)) as shell:
        shell.subscribe(expr, lambda sample: count.__setitem__(0, count[0] + 1))
        write_ready_file(ready, {"pid": os.getpid()})
        while not shell.stop.wait(0.1):
            pass
    print(f"null subscriber: {count[0]} samples", file=sys.stderr)
    return 0


def main() -> int:
    if sys.argv[1:2] == ["--null-subscriber"]:
        return null_subscriber(*sys.argv[2:6])
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/path-3-2-1.toml")
    ap.add_argument("--t-c", type=int, default=100)
    ap.add_argument("--phase", type=int, default=40, help="rounds per phase (recorder on / off; with the compiled "
                    "kernels a round is ~0.1 s: 6 rounds were too short, the recorder's first seconds dominated)")
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=["sample", "all"], choices=["null", "sample", "all"],
                    help="null: a plain subscriber that drops every sample (the Zenoh fan-out alone)")
    ap.add_argument("--sim-rounds", type=int, default=60)
    ap.add_argument("--no-serial", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="dnpg-rec-") as td:
        res = {"scenario": a.scenario, "cpus": os.cpu_count(),
               "distributed": distributed(a.scenario, a.t_c, a.phase, a.cycles, a.modes, Path(td))}
        if not a.no_serial:
            res["serial"] = serial(a.scenario, a.sim_rounds, a.t_c, Path(td))
    costs = [res["distributed"][m]["cost"] for m in a.modes if m != "null"]
    res["target"] = ("--record sample costs at most 5% of consensus steps/s (and of the run's CPU per step) and "
                     "writes at most 100 MB per 1000 rounds")
    def met(mode: str) -> bool:  # the target text above; the disk budget is known only from the serial runs
        d = res["distributed"][mode]
        disk = res["serial"][mode]["mb_per_1000_rounds"] <= 100 if "serial" in res else True
        return d["cost"] <= 0.05 and d["cpu_cost"] <= 0.05 and disk

    res["target_met"] = {m: met(m) for m in a.modes if m != "null"}
    res["max_cost"] = max(costs)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
