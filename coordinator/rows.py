"""A metrics row of metrics.jsonl: what the coordinator writes for round k once its reports and Eval(k+1) are in."""
from __future__ import annotations

import math


def metrics_row(k: int, wall_s: float, ev, reps: dict, live: list[int], iso: list[int], dur: float,
                stall: float) -> dict:
    """Row k from Eval(k+1) (``ev``: J of theta(k+1)) and the reports of round k (``reps``: agent -> Report)."""
    td = [r.td_error for r in reps.values()]
    return {
        "round": k, "wall_s": wall_s, "J": ev.J, "J_half_width": ev.J_half_width, "grad_norm": ev.grad_norm,
        "consensus_error": ev.consensus_error, "td_error": sum(td) / len(td) if td else math.nan,
        "critic_s": max((r.critic_s for r in reps.values()), default=0.0),
        "rejected": _sum_counts(r.rejected for r in reps.values()),
        "rejected_by_agent": {str(i): r.rejected for i, r in sorted(reps.items()) if r.rejected},
        "forward_prob": ev.forward_prob, "live": list(live), "isolated": list(iso), "round_s": dur, "stall_s": stall,
        "resumed": {str(i): r.resumed_from for i, r in sorted(reps.items()) if r.resumed_from >= 0},
    }


def _sum_counts(counts) -> dict[str, int]:
    total: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            total[k] = total.get(k, 0) + v
    return total
