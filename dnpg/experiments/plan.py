"""The plan of ``dnpg experiment paper``: every experiment of the paper's Section VI as jobs.

    dnpg experiment paper --out DIR [--quick] [--distributed] [--seeds N] [--jobs J] [--rounds K]

The configurations (``paper_configs``), each over seeds 0..N-1 (the centralized baseline is
deterministic: one run):

* path-1-1 and path-3-2-1: DNPG (the paper's algorithm: the built-in defaults with the exploration
  term off, ``actor.entropy = 0``) against the centralized exact softmax policy gradient (Mei et al.
  2020) -- J and ||grad J|| versus running time, and the forward-move probabilities at the start
  nodes at iterations 0, K/4, K/2, 3K/4, K (K = 4000: 0, 1000, ..., 4000 as in the paper); the
  exploring DNPG (the built-in defaults as they are, docs/learning.md) is an extra curve and table
  row of this headline comparison;
* |B| = actor.batch ablations: 4, 6, 8 on 1-1; 8, 10, 20 on 3-2-1 (the paper's algorithm);
* isolated agents {1,4} and {2,5} on 3-2-1 (topology.isolate), against no isolation (the paper's algorithm).

Every run is a ``dnpg sim`` (``dnpg run`` with --distributed) or ``dnpg baseline`` subprocess in
its own directory DIR/<scenario>/<config>-K<rounds>/seed<s>, at most --jobs at a time. A run
directory whose summary.json is complete (same rounds and mode) is reused, never redone; a
partial one (interrupted) is redone. Progress lines show done/running/pending and an estimate of
the time left (dnpg.experiments.runner). The figures, DIR/results.md and DIR/results.json come from
dnpg.experiments.report.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path


ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
FULL_ROUNDS, FULL_SEEDS = 4000, 5      # the paper's policy figures run to iteration 4000
QUICK_ROUNDS, QUICK_SEEDS = 250, 2     # --quick: 225 s on a quiet machine (2 jobs, 9411053)
STARTUP_S = 3.0                        # per subprocess: interpreter + torch import
PRIOR_S_PER_ROUND = {("path-1-1", "dnpg"): 0.07, ("path-3-2-1", "dnpg"): 0.09,  # 2 jobs, quiet machine
                     ("path-1-1", "central"): 0.002, ("path-3-2-1", "central"): 0.01}


@dataclass(frozen=True)
class Config:
    """One line of the results table: a scenario, a method and its overrides."""

    key: str
    scenario: str                 # scenario file stem under scenarios/
    method: str                   # "dnpg" | "central"
    label: str
    batch: int | None = None      # actor.batch override (None: the scenario file's |B|)
    isolate: tuple[int, ...] = ()
    explore: bool = False         # keep the defaults' exploration term (False: actor.entropy = 0, the paper's step)

    @property
    def headline(self) -> bool:
        """The centralized baseline or DNPG with the scenario file's settings (no ablation, no isolation)."""
        return self.method == "central" or (self.batch is None and not self.isolate)

    @property
    def tag(self) -> str:
        if self.method == "central":
            return "central"
        return "dnpg" + ("-explore" if self.explore else "") + (f"-B{self.batch}" if self.batch else "") + \
            (f"-iso{'-'.join(map(str, self.isolate))}" if self.isolate else "")


def paper_configs() -> list[Config]:
    c = [Config("p11-central", "path-1-1", "central", "centralized exact PG"),
         Config("p11-dnpg", "path-1-1", "dnpg", "DNPG, paper's actor step"),
         Config("p11-explore", "path-1-1", "dnpg", "DNPG + exploration (built-in defaults)", explore=True),
         Config("p321-central", "path-3-2-1", "central", "centralized exact PG"),
         Config("p321-dnpg", "path-3-2-1", "dnpg", "DNPG, paper's actor step"),
         Config("p321-explore", "path-3-2-1", "dnpg", "DNPG + exploration (built-in defaults)", explore=True)]
    c += [Config(f"p11-B{b}", "path-1-1", "dnpg", f"DNPG |B|={b}", batch=b) for b in (4, 6, 8)]
    c += [Config(f"p321-B{b}", "path-3-2-1", "dnpg", f"DNPG |B|={b}", batch=b) for b in (8, 10, 20)]
    c += [Config("p321-iso14", "path-3-2-1", "dnpg", "DNPG, agents {1,4} isolated", isolate=(1, 4)),
          Config("p321-iso25", "path-3-2-1", "dnpg", "DNPG, agents {2,5} isolated", isolate=(2, 5))]
    return c


@dataclass(frozen=True)
class Job:
    config: Config
    seed: int
    rounds: int
    distributed: bool

    @property
    def mode(self) -> str:
        return "baseline" if self.config.method == "central" else ("distributed" if self.distributed else "serial")

    @property
    def rel(self) -> str:
        c = self.config
        if c.method == "central":
            return f"{c.scenario}/central-K{self.rounds}"
        return f"{c.scenario}/{'dist-' if self.distributed else ''}{c.tag}-K{self.rounds}/seed{self.seed}"

    def argv(self, out: Path, scenarios: Path) -> list[str]:
        c = self.config
        cmd = {"central": "baseline", "dnpg": "run" if self.distributed else "sim"}[c.method]
        args = [sys.executable, "-m", "dnpg.cli", cmd, str(scenarios / f"{c.scenario}.toml"),
                "--out", str(out / self.rel), "--quiet", "--set", f"train.rounds={self.rounds}"]
        if c.method == "dnpg":
            args += ["--set", f"train.seed={self.seed}"]
            if not c.explore:
                args += ["--set", "actor.entropy=0"]  # the paper's actor step (eq. 31)
        if c.batch is not None:
            args += ["--set", f"actor.batch={c.batch}"]
        if c.isolate:
            args += ["--set", f"topology.isolate=[{', '.join(map(str, c.isolate))}]"]
        return args


def plan_jobs(configs: list[Config], seeds: int, rounds: int, distributed: bool) -> list[Job]:
    """In execution order: baselines, the main DNPG runs (every seed), then the rest seed by seed,
    so that an unfinished experiment has the headline comparison first and every figure early."""
    central = [Job(c, 0, rounds, distributed) for c in configs if c.method == "central"]
    main = [c for c in configs if c.method == "dnpg" and c.headline]
    rest = [c for c in configs if c.method == "dnpg" and c not in main]
    return central + [Job(c, s, rounds, distributed) for s in range(seeds) for c in main] + \
        [Job(c, s, rounds, distributed) for s in range(seeds) for c in rest]


def finished_summary(run_dir: Path, job: Job) -> dict | None:
    """The run's summary.json if it is complete and matches the job (rounds, mode), else None."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    ok = isinstance(s, dict) and s.get("rounds") == job.rounds and s.get("mode") == job.mode \
        and s.get("J_final") is not None and (job.config.method == "central" or s.get("seed") == job.seed)
    return s if ok else None
