"""The coordinator's sans-IO core: clocks rounds, keeps the live set, collects reports into rows.

It never touches W, theta or rewards. Round k starts when every agent live in round k-1 has
reported it (an agent that dies mid-round leaves the round's live set: ``Live``); row k of
metrics.jsonl is complete when Eval(k+1) (J of theta(k+1)) and the reports of round k's live
agents are in. After round K-1 it starts the final round K (agents publish theta(K), the
envserver evaluates it, nobody trains) and then publishes Stop.

Liveness comes from Token and Link events (the shell watches Zenoh liveliness tokens and its router link;
``dnpg sim`` announces every process at once): round 0 starts once the envserver and every agent are
announced (``runtime.start_timeout_s``), ``coordinator.liveness`` decides who died (``agent_down``) and who
came back (``agent_up``, rejoining at the next round boundary). Isolation is a plan over rounds
(``topology.isolate``, ``[[faults]]`` isolate/heal, live ``Control`` requests) applied at round boundaries.
On Tick it re-requests a stalled round (``Resend``), so that nothing lost while a process or the router was
down is waited for forever, and gives up (Finished, exit 4) when no row came for ``runtime.round_timeout_s``.

Every event's instructions end the same way (``_conclude``): what timing decided (Decided, ``coordinator.ledger``),
new metrics rows (Rows), at a round boundary or a fault event a Checkpoint and the Status, the messages, and once
row K-1 and J(theta(K)) are in, Finished (what summary.json is made of) before the Stop it publishes. In
``dnpg sim --replay`` (``forced``: the run's dnpg.wire.decisions.Decisions) the live, isolated and reported sets of
every round and K are the run's.
"""
from __future__ import annotations

import math
import statistics

from coordinator.isolation import IsolationPlan
from coordinator.ledger import Ledger
from coordinator.liveness import Liveness
from coordinator import records
from coordinator.records import ROUND_SETS, metrics_row
from dnpg.model.probe import fingerprint
from dnpg.model.problem import Problem
from dnpg.wire import protocol as pr
from dnpg.wire.machine import (Checkpoint, CoreBase, Decided, Finished, Instruction, Link, Notice, Publish, Rows,
                               Status, Tick, Token)
from dnpg.wire.routes import agent_of, subscriptions

EXIT_PEER_LOST = 3   # not every process announced itself within runtime.start_timeout_s
EXIT_STALLED = 4     # no round completed within runtime.round_timeout_s
EXIT_NUMERICS = 5    # a process computes other bits than the coordinator (dnpg.model.probe)


class CoordCore(CoreBase):
    def __init__(self, problem: Problem, run: str, forced=None):
        super().__init__(run, "coord")
        self.p = problem
        self.sc = sc = problem.scenario
        self.forced = forced
        self.K = sc.train.rounds if forced is None else forced.rounds
        self.n = problem.n
        self.resend_s = sc.runtime.resend_s
        self.alive: set[int] = set(range(1, problem.n + 1))  # set from the tokens present when round 0 starts
        self.liveness = Liveness(problem.n)
        self.first_seen: float | None = None  # the first event (the start timeout runs from it)
        self.last_row_at = 0.0  # the last time a row was written (the stall timeout runs from it)
        self.plan = IsolationPlan(sc.topology.isolate, sc.faults)
        self.ledger = Ledger(problem.n, IsolationPlan(sc.topology.isolate, sc.faults))
        self.round = -1
        self.round_live: dict[int, list[int]] = {}
        self.round_start: dict[int, list[int]] = {}  # the live set each round started with
        self.round_reported: dict[int, list[int]] = {}  # the agents whose Report(k-1) it took when round k started
        self.round_iso: dict[int, list[int]] = {}
        self.round_t: dict[int, list[float]] = {}  # round -> [started, completed]
        self.durations: list[float] = []
        self.max_stall = 0.0
        self.reports: dict[int, dict[int, pr.Report]] = {}
        self.evals: dict[int, pr.Eval] = {}
        self.written = -1
        self.t_start: float | None = None
        self.t_progress = 0.0
        self.resends_in_round = 0  # re-requests since the last progress (each doubles the patience)
        self.last_digests: dict[int, dict[str, str]] = {}
        self.agent_stats: dict[int, dict[str, int]] = {}
        self.events: list[dict] = []  # every fault event with its round (summary.json)
        self.pending_start: int | None = None  # a round that waits for a live agent
        self.finished = False
        self.J_initial: float | None = None
        self.J_star: float | None = None  # from Eval(0) (enumerable worlds)
        self.J_final: float | None = None
        self.last_J: float | None = None
        self.J_half_width = {"initial": 0.0, "final": 0.0}  # 95% Monte Carlo half-widths (0: exact J)
        self.marked: tuple | None = None  # (round, events) at the last checkpoint
        self.numerics = fingerprint()  # what every agent and the envserver must compute alike
        self.refused: str | None = None  # why the run was refused (status.json: ``dnpg run`` stops with it)
        self.on_message.update({"report": self.on_report, "eval": self.on_eval, "control": self.on_control,
                                "decision": self.on_decision})
        self.checks.update({"report": self.check_report, "eval": self.check_eval, "decision": self.check_decision})
        self.on_event.update({Tick: self.on_tick, Token: self.on_token, Link: self.on_link})

    def subscriptions(self) -> list[str]:
        return subscriptions(self.keys, "coord")

    def handle(self, event, now: float) -> list[Instruction]:
        if self.first_seen is None:
            self.first_seen = now
        if self.forced is not None and getattr(event, "kind", None) == "report" \
                and agent_of(event.sender) not in self.forced.reported(event.round):
            return []  # a replay: a report the run did not take (its agent was killed or counted out)
        return self._conclude(super().handle(event, now), now)

    # ---- rounds ------------------------------------------------------------------------------
    def _start(self, now: float) -> list[Instruction]:
        """Round 0, once the envserver and every agent are announced (or, resumed, the round it was in)."""
        self.t_start = self.last_row_at = now
        self.alive = {i for i in range(1, self.n + 1) if self.liveness.present(f"agent/{i}")}
        return self._start_round(0, now)

    def _announced(self) -> list[str]:
        return [w for w in ["env/0", *(f"agent/{i}" for i in range(1, self.n + 1))] if not self.liveness.present(w)]

    def _start_round(self, k: int, now: float) -> list[Instruction]:
        self.round = k
        self._progress(now)
        live = sorted(self.alive) if self.forced is None else self.forced.live(k)
        if not live and k < self.K:  # nobody to train: wait for an agent to come back (agent_up)
            self.pending_start = k
            return []
        self.pending_start = None
        iso = sorted(self.plan.at(k)) if self.forced is None else self.forced.isolated(k, sorted(self.plan.at(k)))
        old, new = set(self.round_iso.get(k - 1, ())), set(iso)
        if new - old:
            self._event(k, now, "isolated", agents=sorted(new - old))
        if old - new:
            self._event(k, now, "healed", agents=sorted(old - new))
        reported = sorted(self.reports.get(k - 1, {}))
        if k - 1 in self.round_live:
            self.ledger.round_end(k - 1, self.round_start.get(k - 1, self.round_live[k - 1]), self.round_live[k - 1],
                                  reported)
        self.ledger.round_start(k, live, iso)
        self.round_live[k], self.round_iso[k], self.round_t[k] = live, iso, [now, math.nan]
        self.round_start[k], self.round_reported[k] = live, reported
        msg = self._round_msg(k)
        if self.forced is not None:  # a replay: the deaths of the run's round
            self.round_live[k] = self.forced.live_end(k)
        return [msg]

    def _round_msg(self, k: int, again: bool = False) -> Publish:
        return self._publish(self.keys.round, pr.RoundStart, round=k, live=self.round_live[k], isolated=self.round_iso[k],
                             final=k >= self.K, reported=self.round_reported.get(k, []), again=again)

    def _complete(self, k: int) -> bool:
        need = self.round_live.get(k) if self.forced is None or k not in self.round_live else self.forced.reported(k)
        return need is not None and set(need) <= self.reports.get(k, {}).keys()

    def _maybe_next(self, now: float) -> list[Instruction]:
        """Round k+1 starts once every Report(k) and Eval(k) are in: an Eval lost with a killed envserver stalls the
        round, so it is re-requested (Resend), instead of leaving row k-1 unwritten while later rounds run on."""
        k = self.round
        if k < self.K and self.pending_start is None and self._complete(k) and (k in self.evals or k <= self.written):
            self.round_t[k][1] = now
            return self._start_round(k + 1, now)
        return []

    # ---- reports, evaluations, control requests ---------------------------------------------------
    def check_report(self, msg: pr.Report) -> str | None:
        i = agent_of(msg.sender)
        if not 1 <= i <= self.n:
            return "sender"
        if msg.round != self.round:
            return "window"  # round k+1 starts only once every Report(k) is in
        return "duplicate" if i in self.reports.get(msg.round, {}) else None

    def check_decision(self, msg: pr.Decision) -> str | None:
        return None if 1 <= agent_of(msg.sender) <= self.n else "sender"

    def on_decision(self, msg: pr.Decision, now: float) -> list[Instruction]:
        self.ledger.agent(agent_of(msg.sender), msg.entries)
        return []

    def check_eval(self, msg: pr.Eval) -> str | None:
        if not self.round - 1 <= msg.round <= self.round:
            return "window"  # Eval(k) follows RoundStart(k); it may trail the reports of round k
        if msg.round in self.evals or msg.round <= self.written:
            return "duplicate"  # Eval(k+1) completes row k: anything at or below a written row is old
        return "shape" if len(msg.forward_prob) not in (0, self.p.n) else None

    def _same_numerics(self, msg, who: str) -> list[Instruction]:
        """The run is refused (stopped, exit 5) when a process computes other bits than the coordinator: its digests
        could not equal a serial run's (docs/numerics.md)."""
        if not msg.numerics or msg.numerics == self.numerics or self.finished:
            return []
        self.finished = True
        why = self.refused = (f"{who} computes other bits than the coordinator (numerics fingerprint "
                              f"{msg.numerics}, the coordinator's {self.numerics}): the run could not equal dnpg sim; "
                              f"run the same dnpg, numpy and numba on every host (docs/numerics.md)")
        self._event(msg.round, 0.0, "numerics mismatch", who=who)
        return [Notice(why), Status(self.status()), Finished(why, EXIT_NUMERICS),
                self._publish(self.keys.stop, pr.Stop, round=msg.round, reason="numerics")]

    def on_report(self, msg: pr.Report, now: float) -> list[Instruction]:
        i = agent_of(msg.sender)
        refused = self._same_numerics(msg, f"agent {i}")
        if refused:
            return refused
        self.reports.setdefault(msg.round, {})[i] = msg
        self.ledger.agent(i, msg.decisions)
        self.last_digests[i] = {"theta": msg.theta_digest, "W": msg.W_digest}
        self.agent_stats[i] = {"W_mixed": msg.W_mixed, "missed": msg.missed}
        if msg.resumed_from >= 0:
            self._event(msg.round, now, "resumed", agents=[i], checkpoint_round=msg.resumed_from)
        self._progress(now)
        return self._maybe_next(now)

    def on_eval(self, msg: pr.Eval, now: float) -> list[Instruction]:
        refused = self._same_numerics(msg, "the envserver")
        if refused:
            return refused
        self.evals[msg.round] = msg
        self.ledger.stale(msg.round, msg.stale)
        if msg.round == 0:
            self.J_initial, self.J_star = msg.J, msg.J_star
            self.J_half_width["initial"] = msg.J_half_width
        if msg.J is not None:
            self.last_J = msg.J
        self._progress(now)
        return self._maybe_next(now)

    def _conclude(self, out: list[Instruction], now: float) -> list[Instruction]:
        """Rows, then (at a round boundary or a fault event) Checkpoint and Status, the messages, then Finished + Stop."""
        rows = self._rows(now)
        decided = self.ledger.take()
        head: list[Instruction] = [Decided(decided)] if decided else []  # first: before the checkpoint and messages
        if rows:
            head.append(Rows(rows))
            self.last_row_at = now
        mark = (self.round, len(self.events))
        if self.t_start is not None and (head or mark != self.marked):
            self.marked = mark
            head += [Checkpoint(self.checkpoint(now)), Status(self.status())]
        out = head + out
        K = self.K
        if not self.finished and self.written == K - 1 and K in self.evals:  # row K-1 and J(theta(K)) are in
            self.finished = True
            self.J_final, self.J_half_width["final"] = self.evals[K].J, self.evals[K].J_half_width
            out += [Status(self.status()), Finished("done", 0, self.result(now)),
                    self._publish(self.keys.stop, pr.Stop, round=K, reason="done")]
        return out

    def result(self, now: float) -> dict:
        """What summary.json is made of (dnpg.store.summary.build_summary)."""
        return {"rounds": self.K, "J_initial": self.J_initial, "J_final": self.J_final,
                "J_half_width": dict(self.J_half_width), "wall_s": now - (self.t_start or now),
                "digests": dict(self.last_digests), "J_star": self.J_star,
                "extra": {"rejected": dict(self.rejected), "faults": self.events,
                          "agent_stats": {str(i): d for i, d in sorted(self.agent_stats.items())}}}

    def status(self) -> dict:
        """What ``dnpg status`` shows (RUN_DIR/status.json; the shell adds the wall-clock time)."""
        return {"run": self.keys.run, "round": self.round, "rows": self.written + 1, "rounds": self.K,
                "finished": self.finished, "last_J": self.last_J, "J_star": self.J_star, "alive": sorted(self.alive),
                "live": self.round_live.get(self.round, []), "isolated": self.round_iso.get(self.round, []),
                "resends": sum(1 for e in self.events if e["event"] == "resend"), "max_stall_s": self.max_stall,
                "events": self.events[-20:], "refused": self.refused}

    # ---- liveness: tokens and the router link (coordinator.liveness), checked on every event ----------
    def on_token(self, ev: Token, now: float) -> list[Instruction]:
        self.liveness.token(ev.name, ev.present, now)
        return self._reconcile(now)

    def on_link(self, ev: Link, now: float) -> list[Instruction]:
        self.liveness.link(ev.up, now)
        return self._reconcile(now)

    def _reconcile(self, now: float) -> list[Instruction]:
        if self.t_start is None:  # not started: round 0 waits for every process's token
            return [] if self._announced() else self._start(now)
        up, down = self.liveness.changes(self.alive, now)
        out: list[Instruction] = []
        for i in up:
            out += self.agent_up(i, now)
        for i in down:
            out += [Notice(f"agent {i} is gone (liveliness token deleted) in round {self.round}")]
            out += self.agent_down(i, now)
        return out

    def agent_down(self, i: int, now: float) -> list[Instruction]:
        if i not in self.alive:
            return []
        self.alive.discard(i)
        k = self.round
        self._event(max(k, 0), now, "dead", agents=[i])
        live = self.round_live.get(k)
        if live is None or i not in live or i in self.reports.get(k, {}) or self.finished:
            return []
        self.round_live[k] = [j for j in live if j != i]
        out = [self._publish(self.keys.live, pr.Live, round=k, live=self.round_live[k])]
        return out + self._maybe_next(now)

    def agent_up(self, i: int, now: float) -> list[Instruction]:
        if i in self.alive:
            return []
        self.alive.add(i)
        self._event(max(self.round, 0) + (self.pending_start is None), now, "rejoins", agents=[i])
        if self.pending_start is not None and not self.finished:
            return self._start_round(self.pending_start, now)
        return []

    def _progress(self, now: float) -> None:
        """The run moved (a round started, a report or an evaluation came in): stall detection starts over."""
        self.t_progress, self.resends_in_round = now, 0

    def on_tick(self, ev: Tick, now: float) -> list[Instruction]:
        """Deadlines: the start timeout, the stall timeout, re-requests of a stalled round; and liveness."""
        if self.t_start is None:
            missing = self._announced()
            if missing and now - self.first_seen > self.sc.runtime.start_timeout_s:
                return [Finished(f"not announced within {self.sc.runtime.start_timeout_s:.0f} s: {', '.join(missing)}",
                                 EXIT_PEER_LOST)]
            return self._reconcile(now)
        if now - self.last_row_at > self.sc.runtime.round_timeout_s:
            return [Finished(f"round {self.round} stalled: nothing completed within "
                             f"{self.sc.runtime.round_timeout_s:.0f} s", EXIT_STALLED)]
        return self._reconcile(now) + self._resend(now)

    def _resend(self, now: float) -> list[Instruction]:
        """No progress for ``resend_s``: publish the round again and ask everyone to resend theirs."""
        # a loaded machine has slow rounds, not lost messages: wait for 4 typical rounds at least
        # (the first round has no typical time: each re-request of a round doubles the wait for the next one)
        patience = max(self.resend_s, 4 * statistics.median(self.durations[-20:])) if self.durations else self.resend_s
        patience *= 2 ** min(self.resends_in_round, 6)
        if self.finished or self.round < 0 or self.pending_start is not None or now - self.t_progress < patience:
            return []
        self.t_progress = now
        self.resends_in_round += 1
        k = self.round
        self._event(k, now, "resend")
        return [self._round_msg(k, again=True), self._publish(self.keys.live, pr.Live, round=k, live=self.round_live[k]),
                self._publish(self.keys.resend, pr.Resend, round=k)]

    # ---- live control (dnpg isolate / heal / stop) ------------------------------------------------
    def on_control(self, msg: pr.Control, now: float) -> list[Instruction]:
        first = max(self.round + 1, msg.first if msg.first is not None else 0)
        if msg.action == "stop":  # finish early: the current round is the last one trained
            if not self.finished and self.round < self.K:
                self.K = max(self.round + 1, 1)
                self.ledger.rounds(self.round, self.K)
                self._event(self.round, now, "stop requested", rounds=self.K)
            return [self._publish(self.keys.ack, pr.Ack, round=max(self.round, 0), request=msg.request, ok=True,
                              first=self.K)]
        bad = [i for i in msg.agents if not 1 <= i <= self.n]
        if bad or not msg.agents:
            detail = f"unknown agent id {bad[0]} (agents are 1..{self.n})" if bad else "no agents"
            return [self._publish(self.keys.ack, pr.Ack, round=max(self.round, 0), request=msg.request, ok=False,
                              detail=detail)]
        if msg.action == "isolate":
            if msg.last is not None and msg.last <= first:
                return [self._publish(self.keys.ack, pr.Ack, round=max(self.round, 0), request=msg.request, ok=False,
                                  detail=f"round range {first}:{msg.last} is empty (the next round is {self.round + 1})")]
            self.plan.isolate(msg.agents, first, msg.last)
        else:
            self.plan.heal(msg.agents, first)
        self._event(first, now, f"{msg.action} requested", agents=sorted(msg.agents), until=msg.last)
        return [self._publish(self.keys.ack, pr.Ack, round=max(self.round, 0), request=msg.request, ok=True, first=first)]

    # ---- rows, events, checkpoint ---------------------------------------------------------------
    def _event(self, k: int, now: float, event: str, **fields) -> None:
        self.events.append({"round": k, "event": event, **fields, "at_s": round(now - (self.t_start or 0.0), 3)})
        self.ledger.event(self.events[-1])

    def _rows(self, now: float) -> list[dict]:
        """Every metrics row that is complete now: row k once Eval(k+1) and round k's reports are in."""
        rows: list[dict] = []
        while True:
            k = self.written + 1
            reps, ev = self.reports.get(k, {}), self.evals.get(k + 1)
            if k >= self.K or ev is None or not self._complete(k):
                return rows
            t0, t1 = self.round_t.get(k, [now, now])
            dur = (t1 if t1 == t1 else now) - t0
            recent = self.durations[-20:]
            stall = max(0.0, dur - statistics.median(recent)) if recent else 0.0
            self.durations.append(dur)
            self.max_stall = max(self.max_stall, stall)
            rows.append(metrics_row(k, now - (now if self.t_start is None else self.t_start), ev, reps,
                                    self.round_live.get(k, []), self.round_iso.get(k, []), dur, stall))
            self.written = k
            self.reports.pop(k, None)
            self.evals.pop(k, None)  # Eval(0)'s J is kept as J_initial
            for d in [self.round_t, *(getattr(self, name) for name in ROUND_SETS)]:
                for old in [r for r in d if r < k - 1]:
                    del d[old]

    def checkpoint(self, now: float) -> dict:
        return records.checkpoint(self, now)

    def restore(self, state: dict, now: float, written: int) -> None:
        """Resume a restarted coordinator; ``written`` is the last row in metrics.jsonl (the truth)."""
        records.restore(self, state, now, written)
