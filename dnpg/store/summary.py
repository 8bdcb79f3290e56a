"""summary.json: the same format for dnpg sim, dnpg run and dnpg baseline."""
from __future__ import annotations

from dnpg.model.problem import Problem
from dnpg.store.rundir import gap
from dnpg.model.exact import optimal_J


def reference_values(problem: Problem, J_star: float | None = None) -> dict:
    """The world's size and its optimum J* (given: the envserver's, in Eval(0); else value iteration here)."""
    w = problem.world
    if J_star is None and w.enumerable:
        J_star = optimal_J(w)
    return {"states": w.n_states, "J_star": J_star}


def build_summary(problem: Problem, *, mode: str, run: str, rounds: int, J_initial, J_final, wall_s: float,
                  digests: dict, extra: dict | None = None, J_half_width: dict | None = None,
                  J_star: float | None = None) -> dict:
    """``J_half_width``: {"initial", "final"} 95% Monte Carlo half-widths (0.0 = exact J; default exact).
    ``J_star``: the optimum if known (dnpg sim and run: from the envserver, which has the joint solver at hand)."""
    ref = reference_values(problem, J_star)
    sc = problem.scenario
    out = {
        "run": run, "mode": mode, "scenario": sc.name, "seed": sc.train.seed, "agents": problem.n,
        "rounds": rounds, "states": ref["states"], "J_initial": J_initial, "J_final": J_final,
        "J_initial_half_width": (J_half_width or {}).get("initial", 0.0),
        "J_final_half_width": (J_half_width or {}).get("final", 0.0),
        "J_star": ref["J_star"], "gap": gap(ref["J_star"], J_initial, J_final), "wall_s": wall_s,
        "digests": {str(k): v for k, v in sorted(digests.items())},
    }
    out.update(extra or {})
    return out
