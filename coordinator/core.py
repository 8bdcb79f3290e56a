"""The coordinator's sans-IO core: clocks rounds, collects reports and evaluations into rows.

It never touches W, theta or rewards. Round k is started when every report of round k-1 is
in; row k of metrics.jsonl is complete when Eval(k+1) (J of theta(k+1)) and every Report(k)
have arrived. After round K-1 it starts the final round K (agents publish theta(K), the
envserver evaluates it, nobody trains) and then publishes Stop.
"""
from __future__ import annotations

import math

from dnpg import protocol as pr
from dnpg.emit import Emitter, Out
from dnpg.problem import Problem


class CoordCore(Emitter):
    def __init__(self, problem: Problem, run: str):
        super().__init__(run, "coord")
        self.p = problem
        sc = problem.scenario
        self.K = sc.train.rounds
        self.live = list(range(1, problem.n + 1))
        self.isolated = sorted(sc.topology.isolate)
        self.round = -1
        self.reports: dict[int, dict[int, pr.Report]] = {}
        self.evals: dict[int, pr.Eval] = {}
        self.rows: list[dict] = []  # drained by the shell (written to metrics.jsonl)
        self.written = -1
        self.t_start: float | None = None
        self.last_digests: dict[int, dict[str, str]] = {}
        self.finished = False
        self.J_initial: float | None = None
        self.J_final: float | None = None
        self.J_half_width = {"initial": 0.0, "final": 0.0}  # 95% Monte Carlo half-widths (0: exact J)

    def subscriptions(self) -> list[str]:
        return [self.keys.report("*"), self.keys.eval]


    def start(self, now: float) -> list[Out]:
        self.t_start = now
        return self._start_round(0)

    def _start_round(self, k: int) -> list[Out]:
        self.round = k
        return [self._out(self.keys.round, pr.RoundStart, round=k, live=self.live, isolated=self.isolated,
                          final=k >= self.K)]

    def handle(self, msg: pr.Header, now: float) -> list[Out]:
        out: list[Out] = []
        if isinstance(msg, pr.Report):
            i = int(msg.sender.split("/")[1])
            self.reports.setdefault(msg.round, {})[i] = msg
            self.last_digests[i] = {"theta": msg.theta_digest, "W": msg.W_digest}
            if msg.round == self.round and len(self.reports[msg.round]) == len(self.live):
                out += self._start_round(self.round + 1)
        elif isinstance(msg, pr.Eval):
            self.evals[msg.round] = msg
            if msg.round == 0:
                self.J_initial = msg.J
                self.J_half_width["initial"] = msg.J_half_width
        else:
            return []
        self._rows(now)
        if self.written == self.K - 1 and self.K in self.evals and not self.finished:
            self.finished = True
            self.J_final = self.evals[self.K].J
            self.J_half_width["final"] = self.evals[self.K].J_half_width
            out.append(self._out(self.keys.stop, pr.Stop, round=self.K, reason="done"))
        if self.K == 0 and 0 in self.evals and not self.finished:
            self.finished = True
            self.J_final = self.J_initial
            self.J_half_width["final"] = self.J_half_width["initial"]
            out.append(self._out(self.keys.stop, pr.Stop, round=0, reason="done"))
        return out

    def _rows(self, now: float) -> None:
        while True:
            k = self.written + 1
            reps, ev = self.reports.get(k, {}), self.evals.get(k + 1)
            if k >= self.K or ev is None or len(reps) < len(self.live):
                return
            td = [r.td_error for r in reps.values()]
            self.rows.append({
                "round": k, "wall_s": now - (now if self.t_start is None else self.t_start), "J": ev.J, "J_half_width": ev.J_half_width,
                "grad_norm": ev.grad_norm, "consensus_error": ev.consensus_error,
                "td_error": sum(td) / len(td) if td else math.nan,
                "critic_s": max((r.critic_s for r in reps.values()), default=0.0),
                "rejected": _sum_counts(r.rejected for r in reps.values()),
                "forward_prob": ev.forward_prob, "live": list(self.live), "isolated": list(self.isolated),
            })
            self.written = k
            self.reports.pop(k, None)
            self.evals.pop(k, None)  # Eval(0)'s J is kept as J_initial

    def drain_rows(self) -> list[dict]:
        rows, self.rows = self.rows, []
        return rows


def _sum_counts(counts) -> dict[str, int]:
    total: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            total[k] = total.get(k, 0) + v
    return total
