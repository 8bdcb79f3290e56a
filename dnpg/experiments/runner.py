"""``dnpg experiment paper``: runs the plan's jobs (dnpg.experiments.plan) as child processes (forked from a warm
template: dnpg.run.zygote), ``--jobs`` at a time, with progress lines and a time-left estimate, then writes the report
(dnpg.experiments.report)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from dnpg.errors import UserError
from dnpg.run import zygote
from dnpg.experiments.plan import (FULL_ROUNDS, FULL_SEEDS, PRIOR_S_PER_ROUND, QUICK_ROUNDS, QUICK_SEEDS, ROOT,
                                   SCENARIOS, STARTUP_S, Job, finished_summary, paper_configs, plan_jobs)


def _fmt(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def atomic_write(path: Path, text: str) -> None:
    from dnpg.store.rundir import atomic_write as write  # imported late: `dnpg` startup stays light for every role
    write(path, text)


def _rows_done(run_dir: Path) -> int:
    try:
        with open(run_dir / "metrics.jsonl", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


class Runner:
    """Runs the jobs as child processes (forked from a warm template, or subprocesses with ``DNPG_FORK=0``), ``jobs``
    at a time, with progress and a time-left estimate."""

    def __init__(self, out: Path, jobs: list[Job], parallel: int, scenarios: Path, every_s: float = 30.0,
                 stream=None):
        self.out, self.todo, self.parallel, self.scenarios = out, list(jobs), parallel, scenarios
        self.every_s, self.stream = every_s, stream or sys.stdout
        self.total = len(jobs)
        self.done: dict[str, float] = {}      # rel -> wall of the subprocess (0 for reused)
        self.reused: list[str] = []
        self.failed: dict[str, str] = {}
        self.running: dict[str, tuple[Job, subprocess.Popen | zygote.Forked, float]] = {}
        # the runs are forked from this process once it has loaded what they all load (numba, the compiled kernels,
        # the model: dnpg.run.zygote.warm, in run()), as dnpg run forks its roles: about 1 s less per run;
        # DNPG_FORK=0: each a fresh `python -m dnpg.cli`
        self.forked = zygote.enabled()
        self.rate: dict[tuple[str, str], list[float]] = {}  # measured s/round per (scenario, method)
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        self.stream.write(f"[experiment {_fmt(time.monotonic() - self.t0)}] {text}\n")
        self.stream.flush()

    def _s_per_round(self, job: Job) -> float:
        """Measured seconds per round of this kind of run: finished runs, else the running ones, else a prior."""
        k = (job.config.scenario, job.config.method)
        got = self.rate.get(k)
        if got:
            return sum(got) / len(got)
        now, live = time.monotonic(), []
        for j, _, started in self.running.values():
            n = _rows_done(self.out / j.rel)
            if (j.config.scenario, j.config.method) == k and n >= 5:
                live.append(max(now - started - STARTUP_S, 0.0) / n)
        if live:
            return sum(live) / len(live)
        return PRIOR_S_PER_ROUND.get(k, 0.15 if job.config.method == "dnpg" else 0.01)

    def time_left(self) -> float:
        work = sum(STARTUP_S + j.rounds * self._s_per_round(j) for j in self.todo)
        now = time.monotonic()
        for job, _, started in self.running.values():
            left = max(0, job.rounds - _rows_done(self.out / job.rel))
            work += max(left * self._s_per_round(job), 0.0) if now - started > STARTUP_S else \
                STARTUP_S + job.rounds * self._s_per_round(job)
        lanes = min(self.parallel, max(1, len(self.todo) + len(self.running)))
        return work / lanes

    def status(self) -> dict:
        return {"total": self.total, "done": len(self.done), "reused": len(self.reused), "failed": self.failed,
                "running": sorted(self.running), "pending": len(self.todo),
                "elapsed_s": time.monotonic() - self.t0, "time_left_s": self.time_left(),
                "s_per_round": {f"{k[0]}/{k[1]}": sum(v) / len(v) for k, v in self.rate.items()}}

    def report_progress(self) -> None:
        st = self.status()
        running = ", ".join(f"{j.rel} {_rows_done(self.out / j.rel)}/{j.rounds}" for j, _, _ in self.running.values())
        self.say(f"{st['done']}/{self.total} done ({st['reused']} reused), {len(self.failed)} failed, "
                 f"{len(self.running)} running, {st['pending']} pending; est. time left {_fmt(st['time_left_s'])}"
                 + (f" | {running}" if running else ""))
        atomic_write(self.out / "progress.json", json.dumps(st, indent=2) + "\n")

    def _start(self, job: Job) -> None:
        d = self.out / job.rel
        if d.exists():  # an unfinished run (interrupted): redo it from scratch
            shutil.rmtree(d)
        log = self.out / "logs" / (job.rel.replace("/", "__") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        argv, env = job.argv(self.out, self.scenarios), {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        if self.forked:  # argv: python -m dnpg.cli COMMAND ARGS (every path in it absolute); the child appends
            log.write_bytes(b"")
            proc = zygote.fork_role(argv[3], argv[4:], log, env, sigint=signal.default_int_handler)
        else:
            with open(log, "wb") as f:
                proc = subprocess.Popen(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                        start_new_session=True, env=env)
        self.running[job.rel] = (job, proc, time.monotonic())

    def _reap(self) -> bool:
        changed = False
        for rel, (job, proc, started) in list(self.running.items()):
            rc = proc.poll()
            if rc is None:
                continue
            changed = True
            del self.running[rel]
            wall = time.monotonic() - started
            if rc == 0 and finished_summary(self.out / rel, job) is not None:
                self.done[rel] = wall
                self.rate.setdefault((job.config.scenario, job.config.method), []).append(
                    max(wall - STARTUP_S, 0.0) / max(job.rounds, 1))
                self.say(f"finished {rel} in {wall:.0f} s")
            else:
                log = self.out / "logs" / (rel.replace("/", "__") + ".log")
                last = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()][-1:] or ["(no output)"]
                self.failed[rel] = f"exit {rc}: {last[0][:300]}"
                self.say(f"FAILED {rel}: exit {rc}: {last[0][:300]}")
        return changed

    def stop_all(self) -> None:
        for job, proc, _ in self.running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)  # dnpg run stops its own children on SIGINT
        deadline = time.monotonic() + 10.0
        for job, proc, _ in self.running.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)

    def run(self) -> None:
        pending = []
        for job in self.todo:  # reuse everything that finished
            if finished_summary(self.out / job.rel, job) is not None:
                self.done[job.rel] = 0.0
                self.reused.append(job.rel)
            else:
                pending.append(job)
        self.todo = pending
        if self.forked and self.todo:
            zygote.warm()
        self.say(f"{self.total} runs: {len(self.reused)} already finished (reused), {len(self.todo)} to run, "
                 f"{self.parallel} at a time")
        last = 0.0
        try:
            while self.todo or self.running:
                while self.todo and len(self.running) < self.parallel:
                    self._start(self.todo.pop(0))
                changed = self._reap()
                now = time.monotonic()
                if changed or now - last >= self.every_s:
                    self.report_progress()
                    last = now
                time.sleep(0.2)
        finally:
            self.stop_all()
        self.report_progress()


def _on_sigterm(*_):
    raise KeyboardInterrupt


def paper(out: Path = typer.Option(..., "--out", help="experiment directory (runs, figures, results.md)"),
          quick: bool = typer.Option(False, "--quick", help=f"{QUICK_ROUNDS} rounds, {QUICK_SEEDS} seeds "
                                     "(about 10 minutes on 2 loaded cores)"),
          distributed: bool = typer.Option(False, "--distributed", help="DNPG runs as `dnpg run` (one OS process "
                                           "per agent over Zenoh) instead of `dnpg sim`"),
          seeds: Optional[int] = typer.Option(None, "--seeds", min=1, help=f"seeds 0..N-1 (default {FULL_SEEDS}; "
                                              f"--quick: {QUICK_SEEDS})"),
          jobs: int = typer.Option(2, "--jobs", min=1, help="runs at a time"),
          rounds: Optional[int] = typer.Option(None, "--rounds", min=1, help=f"rounds of every run (default "
                                               f"{FULL_ROUNDS}; --quick: {QUICK_ROUNDS}); tests use a tiny one"),
          report_only: bool = typer.Option(False, "--report-only", help="run nothing: figures and tables from the "
                                           "runs that finished so far"),
          only: str = typer.Option("all", "--only", help="all, or main: only the centralized baseline, DNPG (the paper's "
                                   "actor step) and the exploring DNPG (the headline comparison and the forward "
                                   "probabilities; no |B| ablation, no isolation)"),
          progress_every: float = typer.Option(30.0, "--progress-every", min=0.5, help="seconds between progress lines")):
    """The paper's Section VI: DNPG vs centralized, forward probabilities, |B| ablations, isolated agents."""
    from dnpg.experiments import report as experiment_report  # matplotlib: imported only when drawing
    K = rounds or (QUICK_ROUNDS if quick else FULL_ROUNDS)
    S = seeds or (QUICK_SEEDS if quick else FULL_SEEDS)
    if only not in ("all", "main"):
        raise UserError(f"--only {only!r}: expected all or main")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    out = out.resolve()  # the runs start in the repository's root (ROOT): a relative --out is the caller's, not theirs
    if not SCENARIOS.is_dir():
        raise UserError(f"{SCENARIOS}: the scenario files are missing")
    out.mkdir(parents=True, exist_ok=True)
    configs = paper_configs()
    todo = plan_jobs(configs, S, K, distributed)
    if only == "main":
        todo = [j for j in todo if j.config.headline]
    meta = {"command": " ".join(["dnpg", "experiment", "paper", *sys.argv[3:]]) if sys.argv[1:3] == ["experiment", "paper"]
            else "dnpg experiment paper", "quick": quick, "distributed": distributed, "rounds": K, "seeds": S, "only": only,
            "jobs": jobs, "commit": _commit(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if not report_only:
        atomic_write(out / "plan.json", json.dumps({**meta, "runs": [{"dir": j.rel, "argv": j.argv(out, SCENARIOS)[2:]}
                                                                  for j in todo]}, indent=2) + "\n")
    t0 = time.monotonic()
    runner = None
    if not report_only:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
        runner = Runner(out, todo, jobs, SCENARIOS, every_s=progress_every)
        try:
            runner.run()
        except KeyboardInterrupt:
            typer.echo("experiment: interrupted; finished runs are kept (re-run the command to continue)", err=True)
            raise SystemExit(130)  # (typer.Exit is swallowed by standalone_mode=False)
        finally:
            signal.signal(signal.SIGTERM, old)
    meta["wall_s"] = time.monotonic() - t0
    meta["failed"] = dict(runner.failed) if runner else {}
    meta["report_only"] = report_only
    if report_only:  # keep the command and wall time of the last invocation that ran something
        last = _last_run_meta(out)
        meta = {**meta, **last, "report_command": meta["command"]} if last else meta
    else:
        atomic_write(out / "last_run.json", json.dumps({k: meta[k] for k in ("command", "wall_s", "started",
                                                                             "commit", "jobs")}, indent=2) + "\n")
    files = experiment_report.write_report(out, configs, todo, meta)
    typer.echo(f"experiment: {len(todo)} runs, wall {meta['wall_s']:.0f} s; "
               f"{out / 'results.md'}, {out / 'results.json'}, {len(files)} figures in {out / 'figures'}")
    if meta["failed"]:
        typer.echo(f"experiment: {len(meta['failed'])} runs failed (see {out / 'logs'})", err=True)
        raise SystemExit(1)


def _last_run_meta(out: Path) -> dict:
    """Command and wall time of the last invocation that ran: last_run.json, else plan.json + progress.json."""
    def read(name: str) -> dict:
        try:
            got = json.loads((out / name).read_text())
            return got if isinstance(got, dict) else {}
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return {}
    got = read("last_run.json")
    if not got:
        plan, prog = read("plan.json"), read("progress.json")
        if not plan or "elapsed_s" not in prog:
            return {}
        got = {k: plan[k] for k in ("command", "started", "commit", "jobs") if k in plan}
        got["wall_s"] = prog["elapsed_s"]
    return {**got, "report_only": False}


def _commit() -> str | None:
    try:
        p = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                           timeout=10)
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (p.stdout.strip() + ("+uncommitted changes" if dirty else "")) or None
    except (OSError, subprocess.SubprocessError):
        return None


def register(app: typer.Typer) -> None:
    exp = typer.Typer(no_args_is_help=True, help="Reproduce the paper's experiments (Section VI).")
    exp.command("paper")(paper)
    app.add_typer(exp, name="experiment")
