"""The centralized baseline: exact tabular softmax policy gradient (Mei et al., ICML 2020).

One logit theta(s, a) per joint state and valid joint action, pi = softmax per state, and
gradient ascent with the exact gradient of J (autograd through the exact level solve). It
sees every reward, which is exactly what DNPG avoids; it is the paper's reference curve.
Writes the same run directory as ``dnpg sim`` (metrics.jsonl rows, summary.json).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from dnpg.model.networks import digest
from dnpg.store.summary import build_summary
from dnpg.errors import UserError
from dnpg.model.problem import Problem
from dnpg.run.display import Display
from dnpg.store.rundir import RunDir
from dnpg.model.exact import JointSolver


def run_baseline(problem: Problem, out: str | Path, progress: bool = True) -> dict:
    torch.set_num_threads(1)
    world, sc = problem.world, problem.scenario
    if sc.env.kind != "path":
        raise UserError("baseline: the exact tabular baseline needs a path network's joint table; this env's J is a "
                        "Monte Carlo estimate")
    if not world.enumerable:
        raise UserError(f"baseline: {world.n_states} joint states x {world.n_joint_actions} joint actions is too "
                        "large for the exact tabular baseline (it needs the whole joint table)")
    rounds, eta = sc.baseline.rounds if sc.baseline.rounds is not None else sc.train.rounds, sc.baseline.eta
    rd = RunDir(out).create(sc)
    t0 = time.perf_counter()
    solver = JointSolver(world)
    logits = torch.zeros(solver.n_pairs, dtype=torch.float64)  # uniform policy, as DNPG's start is near-uniform
    start_pairs = solver.pair_state == world.start_index
    bar = Display(rounds, f"baseline {sc.name}", enabled=progress)

    def J_grad(th: torch.Tensor) -> tuple[float, torch.Tensor]:
        th = th.detach().requires_grad_(True)
        J = solver.J(solver.segment_softmax(th))
        (g,) = torch.autograd.grad(J, th)
        return float(J.detach()), g

    J, g = J_grad(logits)
    J_initial = J
    with torch.no_grad():  # iteration 0's forward probabilities (rows start after the first step)
        fwd_initial = _forward_probs(solver, solver.segment_softmax(logits), start_pairs, problem.n)
    for k in range(rounds):
        logits = logits + eta * g  # exact gradient ascent step
        J, g = J_grad(logits)
        with torch.no_grad():
            pi = solver.segment_softmax(logits)
        fwd = _forward_probs(solver, pi, start_pairs, problem.n)
        rd.append_rows([{"round": k, "wall_s": time.perf_counter() - t0, "J": J, "J_half_width": 0.0,
                         "grad_norm": float(g.norm()), "consensus_error": None, "td_error": None,
                         "forward_prob": fwd, "live": [], "isolated": []}])
        bar.update(k + 1, J=f"{J:.5f}")
    bar.close()
    summary = build_summary(problem, mode="baseline", run=rd.path.name, rounds=rounds, J_initial=J_initial,
                            J_final=J, wall_s=time.perf_counter() - t0,
                            digests={"central": {"theta": digest(logits)}}, extra={"eta": eta, "forward_prob_initial": fwd_initial})
    rd.write_json("summary.json", summary)
    return summary


def _forward_probs(solver: JointSolver, pi: torch.Tensor, start_pairs: torch.Tensor, n: int) -> list[float]:
    """Per robot, the marginal probability of not staying at the start state."""
    acts = solver.pair_action[start_pairs]
    p = pi[start_pairs]
    return [float(p[acts[:, i] > 0].sum()) for i in range(n)]
