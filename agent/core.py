"""The agent's sans-IO core: events in, messages out. No sockets, no clocks, no threads.

Round k, as seen by agent i:
  RoundStart(k)            -> publish Theta(k) = (theta_i(k), W_i)
  Batch(k) + Reward_i(k)   -> critic step t = 0: publish W_i(0) (if it has neighbours at t)
  W_j(t) of every in-neighbour j of step t
                           -> W_i(t+1) by the distributed critic step; publish W_i(t+1) ...
  after T_c steps          -> actor step with W_i,out -> theta_i(k+1); publish Report(k)
The same object runs inside ``dnpg sim`` (in-memory bus) and ``dnpg agent`` (Zenoh shell).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from agent import steps
from dnpg.wire import protocol as pr
from dnpg.wire.machine import Emitter, Out
from dnpg.model.networks import ball_distance, digest
from dnpg.model.features import action_features, features
from dnpg.model.problem import Problem, agent_neighbours


def _agent_set(ids: list[int], n: int) -> bool:
    return len(set(ids)) == len(ids) and all(1 <= j <= n for j in ids)


class AgentCore(Emitter):
    def __init__(self, problem: Problem, agent_id: int, run: str):
        super().__init__(run, f"agent/{agent_id}")
        self.p, self.i = problem, agent_id
        sc = problem.scenario
        self.init = problem.init
        self.theta0 = self.init.theta0(agent_id)
        self.theta = self.theta0.clone()
        self.W = self.init.W0.clone()
        self.T_c, self.gamma = sc.critic.T_c, sc.env.gamma
        self.round = -1
        self.isolated: frozenset[int] = frozenset()
        self.dead: frozenset[int] = frozenset()  # agents out of this round (not live at its start, or died in it)
        self.resumed_from = -1  # the checkpointed round this process resumed from (-1: a fresh start)
        self.batch: pr.Batch | None = None
        self.reward: pr.Reward | None = None
        self.t = -1  # critic step in progress (-1: not started)
        self.inbox: dict[tuple[int, int], dict[int, tuple[pr.Tensor, float]]] = {}  # (round, step) -> j -> (W_j(t), dist)
        self.missing: dict[int, frozenset[int]] = {}  # step -> neighbours given up on (deadline)
        self.done_round = -1
        self.stats = {"W_sent": 0, "W_received": 0, "W_mixed": 0, "missed": 0}
        self.rejected: dict[str, int] = {}  # the shell's rejection counters (shared object), for reports
        self._rows: dict[tuple, list[tuple[int, float]]] = {}  # mixing rows by (phase, isolated, missing)
        self.neighbours = frozenset(agent_neighbours(problem, agent_id))  # whose W_j this agent ever mixes
        self._W0 = self.init.W0.numpy().reshape(problem.n, -1)  # flat blocks: the range check of W_j(t)
        self._ball_buf = np.empty_like(self._W0)
        sched = problem.schedule
        self._period = sched.period
        self._phase_nbrs = [frozenset(g.neighbours(agent_id)) & self.neighbours for g in sched.graphs]
        self._nbrs: dict[int, tuple[int, ...]] = {}  # id(row) -> the row's neighbours (without i)
        self.ws = steps.CriticWorkspace(self.init)  # the critic step's buffers (hot path)
        self._W_shape = list(self.W.shape)
        self._W_sender = {f"agent/{j}": j for j in range(1, problem.n + 1)}
        self._W_key = self.keys.W(agent_id)

    # ---- wiring ----------------------------------------------------------------------------
    def subscriptions(self) -> list[str]:
        k = self.keys
        return [k.round, k.stop, k.live, k.batch, k.reward(self.i)] + [k.W(j) for j in sorted(self.neighbours)]

    # ---- checkpoint (written by the shell after every round; a restarted agent resumes from it) --
    def checkpoint(self) -> dict:
        """The state at the end of round ``done_round``: theta_i(k+1), W_i(T_c), counters. Nothing else
        survives a round (W_out's accumulators restart at every round; the agent draws no random numbers)."""
        return {"round": self.done_round, "theta": self.theta.numpy().tobytes(), "W": self.W.numpy().tobytes(),
                "stats": dict(self.stats)}

    def restore(self, state: dict) -> None:
        as_t = lambda b, like: torch.frombuffer(bytearray(b), dtype=torch.float64).reshape(like.shape).clone()
        self.theta, self.W = as_t(state["theta"], self.theta0), as_t(state["W"], self.init.W0)
        self.ws.dist = math.inf  # unknown: the first critic step measures it
        self.round = self.done_round = self.resumed_from = int(state["round"])
        self.stats.update(state["stats"])

    # ---- validation of what decoded fine but does not fit this run ---------------------------
    def _fits(self, msg: pr.Header) -> str | None:
        """None if the message fits this run's shapes, ranges and round window, else the rejection reason.
        Nothing a legitimate peer sends is ever rejected: each window is what the round protocol allows."""
        world, n, T_c = self.p.world, self.p.n, self.T_c
        if isinstance(msg, pr.WMsg):
            v = self._W_verdict(msg)
            return v if isinstance(v, str) else None
        elif isinstance(msg, pr.Reward):
            if msg.r.shape != [T_c] or msg.r.dtype != "<f8":
                return "shape"
            if msg.agent != self.i:
                return "sender"
            if msg.round != self.round:
                return "window"
            if self.reward is not None:
                return "duplicate"
            c = self.p.scenario.env
            r = msg.r.numpy()
            if r.size and (r.max() > 0.0 or r.min() < -(c.r_cost + c.r_collision)):
                return "range"  # r_i is 0, -r_cost or -r_cost - (p/N) r_collision
        elif isinstance(msg, pr.RoundStart):
            if msg.round <= self.round:
                return "duplicate"
            # a later round than the next one is legitimate: a restarted agent resumes from its checkpoint, and an
            # agent counted out of round k (frozen past its lease) finds the coordinator has moved on; K is the last
            if msg.round > self.p.scenario.train.rounds:
                return "window"
            if not _agent_set(msg.live, n) or not _agent_set(msg.isolated, n):
                return "range"
        elif isinstance(msg, pr.Live):
            if not _agent_set(msg.live, n):
                return "range"
        elif isinstance(msg, pr.Batch):
            want = {"s": [T_c, n], "a": [T_c, n], "s2": [T_c, n], "a2": [T_c, n],
                    "bs": [self.p.scenario.actor.batch, n], "ba": [self.p.scenario.actor.batch, n]}
            if any(getattr(msg, f).shape != shp or getattr(msg, f).dtype != "<i8" for f, shp in want.items()):
                return "shape"
            if msg.round != self.round:
                return "window"
            if self.batch is not None:
                return "duplicate"
            for sf, af in (("s", "a"), ("s2", "a2"), ("bs", "ba")):
                st, ac = getattr(msg, sf).numpy(), getattr(msg, af).numpy()
                if st.min() < 0 or st.max() >= world.n_nodes or ac.min() < 0 or (ac >= world.n_actions[st]).any():
                    return "range"
                if not world.reachable_mask[np.arange(n), st].all():
                    return "range"  # a robot where it can never be (no draw of the samplers puts it there)
        return None

    def _W_verdict(self, msg: pr.WMsg) -> str | float | None:
        """A W_j(t): the rejection reason, None to drop it (stale, or j is no neighbour of i at step t in the
        schedule: it can never be mixed, so its values are not even looked at), or, to keep it, its distance
        max_j ||W_j - W(0)_j|| from the initialisation (the critic step bounds its own distance with it)."""
        if msg.W.shape != self._W_shape or msg.W.dtype != "<f8":
            return "shape"
        j = self._W_sender.get(msg.sender)
        if j not in self.neighbours:
            return "sender"
        if msg.round < self.round or (msg.round == self.round and msg.step < max(self.t, 0)):
            return None  # stale, not an error: every subscriber of W_j gets it, needed at step t or not
        if not (msg.round <= self.round + 1 and msg.step < self.T_c):
            return "window"
        if j not in self._phase_nbrs[(msg.round * self.T_c + msg.step) % self._period]:
            return None  # for a neighbour of step t' != t (both subscribe to W_j): not an error either
        if j in self.inbox.get((msg.round, msg.step), ()):
            return "duplicate"  # the first W_j(t) counts; a second one cannot replace it
        dist = ball_distance(msg.W.data, self._W0, self._ball_buf)
        if not dist <= self.init.radius * (1 + 1e-9):
            return "range"  # every W_j(t) a peer sends is projected onto S_B^W
        return dist

    def _on_W(self, msg: pr.WMsg) -> list[Out]:
        v = self._W_verdict(msg)
        if v is None:
            return []
        if isinstance(v, str):
            return self._reject(v)
        self.inbox.setdefault((msg.round, msg.step), {})[self._W_sender[msg.sender]] = (msg.W, v)
        self.stats["W_received"] += 1
        with torch.inference_mode():  # no autograd bookkeeping: about 25% off every critic step
            return self._advance()

    # ---- events ----------------------------------------------------------------------------
    def handle(self, msg: pr.Header) -> list[Out]:
        if msg.kind == "W":  # the hot path: T_c of them per neighbour and round (half of them dropped unread)
            return self._on_W(msg)
        with torch.inference_mode():
            return self._handle(msg)

    def _handle(self, msg: pr.Header) -> list[Out]:
        reason = self._fits(msg)
        if reason is not None:
            return self._reject(reason)
        if isinstance(msg, pr.RoundStart):
            return self._on_round(msg)
        if isinstance(msg, pr.Live):
            return self._on_live(msg)
        if isinstance(msg, pr.Batch):
            if msg.round == self.round and self.batch is None:
                self.batch = msg
                return self._maybe_start()
            return []
        if isinstance(msg, pr.Reward):
            if msg.agent == self.i and msg.round == self.round and self.reward is None:
                self.reward = msg
                return self._maybe_start()
            return []
        return []

    def give_up(self, step: int, agents: set[int]) -> list[Out]:
        """Deadline for W_j(step) expired: mix without them (their weight stays on the diagonal)."""
        if step != self.t:
            return []
        self.missing[step] = self.missing.get(step, frozenset()) | frozenset(agents)
        self.stats["missed"] += len(agents)
        with torch.inference_mode():
            return self._advance()

    def _on_round(self, msg: pr.RoundStart) -> list[Out]:
        if msg.round <= self.round:
            return []
        self.round = msg.round
        self.isolated = frozenset(msg.isolated)
        self.dead = frozenset(range(1, self.p.n + 1)) - frozenset(msg.live)
        self.batch = self.reward = None
        self.t = -1
        self.missing = {}
        self.inbox = {key: v for key, v in self.inbox.items() if key[0] >= msg.round}
        if self.i in self.dead:  # not live in this round (e.g. restarted during it): sit it out
            self.t, self.done_round = self.T_c, self.round
            return []
        return [self._out(self.keys.theta(self.i), pr.Theta, round=self.round,
                          theta=pr.Tensor.of(self.theta), W=pr.Tensor.of(self.W))]

    def _on_live(self, msg: pr.Live) -> list[Out]:
        """Agents died during this round: drop their edges from the current step on (DESIGN.md, failure rules)."""
        if msg.round != self.round:
            return []
        dead = frozenset(range(1, self.p.n + 1)) - frozenset(msg.live)
        if dead <= self.dead:
            return []
        self.dead = self.dead | dead
        if self.i in dead:  # counted out (frozen past its lease): no actor step, no report this round
            self.t, self.done_round = self.T_c, self.round
            return []
        return self._advance()

    # ---- the distributed critic step -------------------------------------------------------
    def _maybe_start(self) -> list[Out]:
        if self.batch is None or self.reward is None or self.t >= 0:
            return []
        sc = self.p.scenario
        b, world = self.batch, self.p.world
        X = features(self.p.feature_name, world, b.s.numpy(), b.a.numpy())
        X2 = features(self.p.feature_name, world, b.s2.numpy(), b.a2.numpy())
        self.XX = torch.stack([X, X2], dim=-1).contiguous()  # (T_c, N, d, 2): features of z and z'
        self.X0 = self.XX[:, :, None, :, 0]  # x of z as critic_step's TD term reads it: XX[t][:, None, :, 0]
        self.x_max = X.norm(dim=-1).amax(-1).tolist()  # max_j ||x_j(z_t)||: bounds the TD step's size
        self.etas = [steps.step_size(t, sc.critic.eta_c, sc.critic.schedule, self.gamma) for t in range(self.T_c)]
        self.r = self.reward.r.numpy().tolist()
        if not sc.critic.warm_start:
            self.W = self.init.W0.clone()
            self.ws.dist = 0.0
        self.acc = torch.zeros_like(self.W)
        self.eta_sum = 0.0
        self.td_abs = 0.0
        self.t0 = time.perf_counter()
        self.t = 0
        return self._publish_W(self._row(0)) + self._advance()

    def _row(self, t: int) -> list[tuple[int, float]]:
        sched = self.p.schedule
        phase = (self.round * self.T_c + t) % sched.period
        gone = self.missing.get(t)
        if self.dead:  # hot path: no set is built while nobody is dead or missing
            gone = self.dead | gone if gone else self.dead
        missing = frozenset((min(self.i, j), max(self.i, j)) for j in gone if j != self.i) if gone else frozenset()
        key = (phase, self.isolated, missing)
        row = self._rows.get(key)
        if row is None:
            row = self._rows[key] = sched.mixing_row(self.i, phase, self.isolated, missing)
            self._nbrs[id(row)] = tuple(j for j, _ in row if j != self.i)
        return row

    def _publish_W(self, row: list[tuple[int, float]]) -> list[Out]:
        if len(row) == 1:
            return []  # nobody listens at this step
        self.stats["W_sent"] += 1
        self.seq += 1  # as Emitter._out, minus its per-call overhead (hot path)
        return [Out(self._W_key, pr.w_message(self.keys.run, self.sender, self.round, self.t, self.seq,
                                              self.W.numpy().tobytes(), self._W_shape))]

    def waiting_for(self) -> set[int]:
        """Neighbours whose W_j(t) the current step still needs."""
        if self.t < 0 or self.t >= self.T_c:
            return set()
        return self._missing_from(self._row(self.t))

    def _missing_from(self, row: list[tuple[int, float]]) -> set[int]:
        have = self.inbox.get((self.round, self.t), {})
        return {j for j in self._nbrs[id(row)] if j not in have}

    def _advance(self) -> list[Out]:
        out: list[Out] = []
        while 0 <= self.t < self.T_c:
            t, row = self.t, self._row(self.t)
            got = self.inbox.get((self.round, t), {})
            if any(j not in got for j in self._nbrs[id(row)]):
                break
            self.inbox.pop((self.round, t), None)
            # steps.critic_step(row, {j: W_j}, i, XX[t], ...) on preallocated buffers (bitwise the same);
            # neighbours' W_j(t) are read-only views of the message bytes
            Ws = [self.W if j == self.i else got[j][0].view() for j, _ in row]
            far = max((got[j][1] for j in self._nbrs[id(row)]), default=0.0)  # neighbours' distances from W(0)
            eta = self.etas[t]
            self.stats["W_mixed"] += len(row) - 1
            self.acc.add_(self.W, alpha=eta)  # W_i,out accumulates W_i(t), t = 0..T_c-1
            self.eta_sum += eta
            self.W, delta = self.ws.step(row, Ws, self.W, self.XX[t], self.X0[t], self.r[t], eta, self.gamma, far,
                                         self.x_max[t])
            self.td_abs += abs(delta)
            self.t = t + 1
            if self.t < self.T_c:
                out += self._publish_W(self._row(self.t))
        if self.t == self.T_c and self.done_round < self.round:
            out += self._actor()
        return out

    def _take_resumed(self) -> int:
        r, self.resumed_from = self.resumed_from, -1
        return r

    # ---- the decentralized actor step ------------------------------------------------------
    def _actor(self) -> list[Out]:
        t1 = time.perf_counter()
        sc, b, world = self.p.scenario, self.batch, self.p.world
        bs, ba = b.bs.numpy(), b.ba.numpy()
        W_out = steps.weighted_output(self.acc, self.eta_sum)
        X = features(self.p.feature_name, world, bs, ba)
        Xa = action_features(self.p.feature_name, world, bs)
        valid = torch.from_numpy(world.valid(bs))
        g = steps.actor_gradient(self.i, self.theta, W_out, X, Xa, valid, torch.from_numpy(ba), self.init,
                                 sc.actor.estimator)
        if self.round >= sc.actor.warmup:  # warm-up rounds evaluate the initial policy only
            self.theta = steps.actor_step(self.theta, self.theta0, g, sc.actor.eta_a, self.init.radius)
        self.done_round = self.round
        t2 = time.perf_counter()
        return [self._out(self.keys.report(self.i), pr.Report, round=self.round, td_error=self.td_abs / self.T_c,
                          critic_s=t1 - self.t0, actor_s=t2 - t1, missed=self.stats["missed"],
                          W_mixed=self.stats["W_mixed"], resumed_from=self._take_resumed(),
                          rejected=dict(self.rejected),
                          theta_digest=digest(self.theta), W_digest=digest(self.W))]
