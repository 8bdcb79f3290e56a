"""What the coordinator writes and reads back: a row of metrics.jsonl (round k, once its reports and Eval(k+1) are
in) and its checkpoint (``checkpoint`` / ``restore`` of a coordinator.core.CoordCore)."""
from __future__ import annotations

import math
import statistics

from dnpg.wire import protocol as pr
from dnpg.wire.routes import agent_of

ROUND_SETS = ("round_live", "round_iso", "round_start", "round_reported")  # round -> agents (checkpointed)


def metrics_row(k: int, wall_s: float, ev, reps: dict, live: list[int], iso: list[int], dur: float,
                stall: float) -> dict:
    """Row k from Eval(k+1) (``ev``: J of theta(k+1)) and the reports of round k (``reps``: agent -> Report)."""
    td = [r.td_error for r in reps.values()]
    return {
        "round": k, "wall_s": wall_s, "J": ev.J, "J_half_width": ev.J_half_width, "grad_norm": ev.grad_norm,
        "consensus_error": ev.consensus_error, "td_error": sum(td) / len(td) if td else math.nan,
        "critic_s": max((r.critic_s for r in reps.values()), default=0.0),
        "steps_s": statistics.median([r.steps_s for r in reps.values()]) if reps else 0.0,  # the median agent's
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


def checkpoint(core, now: float) -> dict:
    """The state a restarted coordinator resumes from (``restore``)."""
    return {"round": core.round, "written": core.written, "elapsed": now - (core.t_start or now),
            "J_initial": core.J_initial, "J_star": core.J_star, "last_J": core.last_J,
            **{name: {str(k): v for k, v in getattr(core, name).items()} for name in ROUND_SETS},
            "round_t": {str(k): [t - (core.t_start or 0.0) for t in v] for k, v in core.round_t.items()},
            "durations": core.durations[-20:], "max_stall": core.max_stall, "plan": core.plan.state(),
            "events": core.events,
            "digests": {str(i): d for i, d in core.last_digests.items()},
            "agent_stats": {str(i): d for i, d in core.agent_stats.items()},
            "reports": [pr.encode(r) for rs in core.reports.values() for r in rs.values()],
            "evals": [pr.encode(e) for e in core.evals.values()]}


def restore(core, state: dict, now: float, written: int) -> None:
    """Resume a restarted coordinator; ``written`` is the last row in metrics.jsonl (the truth)."""
    core.t_start = now - state["elapsed"]
    core.round, core.written = state["round"], written
    core.J_initial, core.J_star, core.last_J = state["J_initial"], state.get("J_star"), state["last_J"]
    for name in ROUND_SETS:
        setattr(core, name, {int(k): v for k, v in state.get(name, {}).items()})
    core.liveness.restarted(now)  # an agent whose token does not come back is dead (coordinator.liveness)
    core.round_t = {int(k): [t + core.t_start for t in v] for k, v in state["round_t"].items()}
    core.durations, core.events = list(state["durations"]), list(state["events"])
    core.max_stall = state["max_stall"]
    core.plan.restore(state["plan"])
    core.last_digests = {int(i): d for i, d in state["digests"].items()}
    core.agent_stats = {int(i): d for i, d in state["agent_stats"].items()}
    for b in state["reports"]:
        r = pr.decode(b)
        if r.round > written:
            core.reports.setdefault(r.round, {})[agent_of(r.sender)] = r
    for b in state["evals"]:
        e = pr.decode(b)
        if e.round > written:
            core.evals[e.round] = e
    core.t_progress = -math.inf  # re-request the round at once (tick)
    core.last_row_at = now
    core._event(max(core.round, 0), now, "coordinator restarted")
