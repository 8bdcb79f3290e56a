"""Learning on PettingZoo envs: DNPG with the built-in defaults on MPE2 simple_spread (N = 3, local reward on), JSON out.

    python bench/envs_learning.py [--seeds 5] [--jobs 2] [--scenario scenarios/mpe-simple-spread.toml]
                                  [--methods dnpg isolated] [--set section.key=value ...] [--runs DIR]
                                  [--reference-episodes 4000]

Every run is a real ``dnpg sim`` subprocess (``nice -n --nice``), ``--jobs`` at a time, on the shipped scenario file
as it is (no learning settings in it: the built-in defaults) plus any --set. Methods:

* ``dnpg``: the built-in defaults;
* ``isolated``: the isolated-critics ablation, every agent cut from the communication graph for the whole run
  (``topology.isolate = [1..N]``): each critic learns from its own agent's reward only.

References, by Monte Carlo on the same env with the same evaluator (``envserver.sampler.monte_carlo_J``) and
``--reference-episodes`` episodes: the uniform policy (every agent uniform over its actions) and a scripted policy in
which each agent heads for a landmark of its own (the assignment of agents to landmarks with the least total
distance, recomputed from the state at every step; each agent steers at its landmark with a braking rule of MPE's
dynamics: velocity damping 0.25, dt 0.1). Per method: the final J of every seed with its 95% interval, the
normalised score (J - J_uniform) / (J_scripted - J_uniform), its median and worst, the wall time of every run and
the learning curve (J at every Monte Carlo evaluation, and its normalised score). ``target_met`` = median score of
``dnpg`` >= 0.5 and every run under 30 minutes.
"""
from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
TARGET = {"median_score": 0.5, "wall_s": 1800.0}
SCENARIO = ROOT / "scenarios" / "mpe-simple-spread.toml"


class ScriptedSpread:
    """simple_spread's scripted reference: each agent heads for a landmark of its own. Reads the state vector (the
    env's state(): every agent's observation [vel 2, pos 2, landmarks' relative positions 2N, other agents' 2(N-1),
    communication 2(N-1)], in possible_agents order)."""

    def __init__(self, n: int):
        self.n, self.obs = n, 4 + 2 * n + 4 * (n - 1)
        self.perms = [np.array(p) for p in itertools.permutations(range(n))]

    def targets(self, s: np.ndarray) -> np.ndarray:
        """(N, 2) landmark of every agent: the assignment with the least total distance."""
        o = s.reshape(self.n, self.obs)
        pos = o[:, 2:4]
        marks = pos[0] + o[0, 4:4 + 2 * self.n].reshape(self.n, 2)  # agent 0's relative view, made absolute
        dist = np.sqrt(((pos[:, None, :] - marks[None, :, :]) ** 2).sum(-1))  # (agent, landmark)
        best = min(self.perms, key=lambda p: dist[np.arange(self.n), p].sum())
        return marks[best]

    def act(self, states: np.ndarray, masks: np.ndarray, rng) -> np.ndarray:
        out = np.zeros((len(states), self.n), dtype=np.int64)
        for b, s in enumerate(states):
            o = s.reshape(self.n, self.obs)
            vel, pos, goal = o[:, 0:2], o[:, 2:4], self.targets(s)
            err = goal - (pos + 0.4 * vel)  # where the agent would coast to (sum of 0.1 * 0.75^t)
            for j in range(self.n):
                ax = int(np.argmax(np.abs(err[j])))
                if abs(err[j, ax]) < 0.02:
                    continue  # 0: no action
                out[b, j] = (1 if err[j, ax] < 0 else 2) if ax == 0 else (3 if err[j, ax] < 0 else 4)
        return out


def references(scenario: Path, episodes: int, seed: int = 0) -> dict:
    """J of the uniform and the scripted policy, Monte Carlo with the evaluator every run uses."""
    from dnpg.envs import make_env
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    from dnpg.model.rng import stream
    from envserver.sampler import UniformPolicy, monte_carlo_J
    p = Problem(resolve(load_scenario(scenario), in_process=True))
    env = make_env(p)
    out = {}
    for name, pol in (("uniform", UniformPolicy()), ("scripted", ScriptedSpread(p.n))):
        t0 = time.monotonic()
        mc = monte_carlo_J(env, pol, stream(seed, "bench", "reference", name), episodes=episodes)
        out[name] = {"J": mc.J, "half_width": mc.half_width, "episodes": mc.episodes, "wall_s": time.monotonic() - t0}
    return out


def _run(cmd: list[str], out: Path, nice: int) -> dict:
    if (out / "summary.json").exists() and (out / "bench-cmd.json").exists() \
            and json.loads((out / "bench-cmd.json").read_text()) == cmd:
        return {**json.loads((out / "summary.json").read_text()), "curve": _curve(out), "reused": True}
    p = subprocess.run(["nice", "-n", str(nice), sys.executable, "-m", "dnpg.cli", *cmd, "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=7200)
    if p.returncode != 0:
        return {"error": p.stderr.strip()[-500:]}
    (out / "bench-cmd.json").write_text(json.dumps(cmd))
    return {**json.loads((out / "summary.json").read_text()), "curve": _curve(out)}


def _curve(out: Path) -> list[list[float]]:
    """[round + 1, J, half-width] at every Monte Carlo evaluation (row k holds J(theta(k+1)))."""
    rows = [json.loads(line) for line in open(out / "metrics.jsonl") if line.strip()]
    return [[r["round"] + 1, r["J"], r["J_half_width"]] for r in rows if r.get("J") is not None]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--nice", type=int, default=15)
    ap.add_argument("--scenario", type=Path, default=SCENARIO)
    ap.add_argument("--methods", nargs="+", default=["dnpg", "isolated"], choices=["dnpg", "isolated"])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--runs", type=Path, default=None, help="keep the run directories here (a finished run with the "
                    "same command is reused)")
    ap.add_argument("--reference-episodes", type=int, default=4000)
    a = ap.parse_args()
    extra = [x for s in a.sets for x in ("--set", s)]
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    t0 = time.monotonic()
    cached = a.runs / "references.json" if a.runs else None
    key = {"scenario": str(a.scenario), "episodes": a.reference_episodes}
    if cached and cached.exists() and json.loads(cached.read_text()).get("key") == key:
        ref = json.loads(cached.read_text())["references"]
    else:
        ref = references(a.scenario, a.reference_episodes)
        if cached:
            a.runs.mkdir(parents=True, exist_ok=True)
            cached.write_text(json.dumps({"key": key, "references": ref}))
    Ju, Js = ref["uniform"]["J"], ref["scripted"]["J"]
    score = lambda J: (J - Ju) / (Js - Ju)  # noqa: E731
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    n = len(resolve(load_scenario(a.scenario), in_process=True).env.spec.agents)
    if a.runs:
        a.runs.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dnpg-envs-") as tmp:
        base = a.runs or Path(tmp)
        jobs = {}
        with ThreadPoolExecutor(a.jobs) as pool:
            for method in a.methods:
                for seed in seeds:
                    iso = ["--set", f"topology.isolate={list(range(1, n + 1))}"] if method == "isolated" else []
                    cmd = ["sim", str(a.scenario), "--set", f"train.seed={seed}", *extra, *iso]
                    jobs[(method, seed)] = pool.submit(_run, cmd, base / f"{a.scenario.stem}-{method}-{seed}", a.nice)
        res = {k: v.result() for k, v in jobs.items()}
    out: dict = {"scenario": str(a.scenario.relative_to(ROOT) if a.scenario.is_relative_to(ROOT) else a.scenario),
                 "seeds": seeds, "overrides": a.sets, "references": ref, "target": TARGET, "methods": {},
                 "wall_s": time.monotonic() - t0}
    for method in a.methods:
        runs = [res[(method, s)] for s in seeds]
        ok = [r for r in runs if "error" not in r]
        sc = [score(r["J_final"]) for r in ok]
        out["methods"][method] = {
            "J_final": [r["J_final"] for r in ok], "J_final_half_width": [r["J_final_half_width"] for r in ok],
            "J_initial": [r["J_initial"] for r in ok], "score": sc,
            "median_score": statistics.median(sc) if sc else None, "worst_score": min(sc) if sc else None,
            "wall_s": [r["wall_s"] for r in ok], "rounds": ok[0]["rounds"] if ok else None,
            "curves": [[[k, J, hw, score(J)] for k, J, hw in r["curve"]] for r in ok],
            "errors": [r["error"] for r in runs if "error" in r],
        }
    d = out["methods"].get("dnpg", {})
    out["target_met"] = bool(d.get("score")) and not d["errors"] and d["median_score"] >= TARGET["median_score"] \
        and all(w < TARGET["wall_s"] for m in out["methods"].values() for w in m["wall_s"])
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
