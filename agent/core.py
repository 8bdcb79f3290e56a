"""The agent's sans-IO core: events in, instructions out. No sockets, no clock of its own, no threads.

Round k (Algorithm 1), as seen by agent i:

  RoundStart(k)           -> publish Theta(k) = (theta_i(k), W_i)                       (to the envserver)
  Batch(k) + Reward_i(k)  -> the critic starts: publish W_i(0) on the key of step 0's phase
  W_j(t) of every neighbour j of step t
                          -> W_i(t+1) by the distributed critic step, eqs. (28a)-(28c); publish W_i(t+1)
  after T_c steps         -> W_i,out (eq. 29), the actor step (eqs. 30, 31) -> theta_i(k+1);
                             checkpoint, then publish Report(k)                          (to the coordinator)

A neighbour whose W_j(t) does not come within ``runtime.step_timeout_s`` (checked on Tick) or that dies (Live)
is mixed out of step t: its weight stays on the diagonal, on both ends (docs/robustness.md). What timing decided
(mixed out, a round left unfinished, the round a restarted process joined) is noted by ``agent.decisions`` and, in
``dnpg sim --replay``, forced from the run's record instead.
The same object runs inside ``dnpg sim`` (in-memory bus) and ``dnpg agent`` (Zenoh shell).
"""
from __future__ import annotations

import math

import numpy as np

from agent import checks, steps
from agent.decisions import Notes
from agent.receive import Receive
from agent.state import Critic, Mix, RoundState, Row
from dnpg.model.features import action_features, features
from dnpg.model.networks import digest
from dnpg.model.probe import fingerprint
from dnpg.model.problem import Problem, agent_neighbours, agent_phase_neighbours
from dnpg.wire import protocol as pr
from dnpg.wire.wframe import WFrames
from dnpg.wire.machine import Checkpoint, CoreBase, Instruction, Notice, Publish, Tick
from dnpg.wire.routes import agent_of, subscriptions

class AgentCore(Receive, CoreBase):
    W_range_checked = True  # every W_j(t) goes through the range check, which also rejects non-finite values

    def __init__(self, problem: Problem, agent_id: int, run: str, forced=None):
        super().__init__(run, "agent", agent_id)
        self.p, self.i = problem, agent_id
        sc = problem.scenario
        self.init = problem.init
        self.T_c, self.gamma, self.timeout = sc.critic.T_c, sc.env.gamma, sc.runtime.step_timeout_s
        # the parameters and what survives a round (numpy; W_i(t) lives in the frame it travels in)
        self.theta0 = self.init.theta0_np(agent_id)
        self.theta = self.theta0.copy()
        self._W_shape = list(self.init.W0_np.shape)
        self.frames = WFrames(run, self.sender, self._W_shape)
        self._new_W(self.init.W0_flat)
        self.done_round = -1
        self.resumed_from = -1  # the checkpointed round this process resumed from (-1: a fresh start)
        self.stats = {"W_sent": 0, "W_received": 0, "W_mixed": 0, "missed": 0}
        self.r = RoundState(-1, frozenset(), frozenset(), t=self.T_c)
        # W_j(t) received for steps not yet mixed, also of the next round: (round, step) -> j -> (W_j(t), a view of
        # the bytes it came in; its distance from W(0); the message)
        self.inbox: dict[tuple[int, int], dict[int, tuple[np.ndarray, float, pr.WMsg]]] = {}
        # the topology: whose W this agent ever mixes, and in which phase of the schedule
        sched = problem.schedule
        self.period = sched.period
        self.neighbours = frozenset(agent_neighbours(problem, agent_id))
        self.notes = Notes(agent_id, self.neighbours, forced)  # what timing decides (a replay: the run's record)
        self.phase_nbrs = [frozenset(g.neighbours(agent_id)) & self.neighbours for g in sched.graphs]
        self._mixes: dict[tuple, Mix] = {}  # mixing rows by (phase, isolated, missing pairs)
        self._W_keys = [self.keys.W(agent_id, phase) for phase in range(self.period)]
        self._sender_ids = {f"agent/{j}": j for j in self.neighbours}
        self.ws = steps.CriticStep(self.init)  # the critic step's kernel (hot path)
        self._radius_ok = self.init.radius * (1 + 1e-9)  # the range check's radius (1e-9 relative slack)
        self._path = problem.scenario.env.kind == "path"  # the batch's range check: node indices, or float vectors
        self.on_message.update({"round": self.on_round, "live": self.on_live, "batch": self.on_batch,
                                "reward": self.on_reward, "W": self.on_W})
        self.checks.update({"round": self.check_round, "live": self.check_live, "batch": self.check_batch,
                            "reward": self.check_reward, "W": self.check_W})
        self.on_event[Tick] = self.on_tick
        self._frames_expected()

    def handle(self, event, now: float) -> list[Instruction]:
        if getattr(event, "kind", None) == "W":  # the hot path, straight to its handler
            return self.on_W(event, now)
        return super().handle(event, now)

    def _new_W(self, values: np.ndarray) -> None:
        """W_i := ``values``, in a free frame (``self.frame``, which the pool never hands out while it is W_i's)."""
        frame = self.frames.take(busy=getattr(self, "frame", None))
        frame.data[:] = values
        self.frame, self.W = frame, frame.data

    @property
    def round(self) -> int:
        return self.r.k

    @property
    def t(self) -> int:
        return self.r.t

    def subscriptions(self) -> list[str]:
        return subscriptions(self.keys, "agent", self.i, agent_phase_neighbours(self.p, self.i))

    # ---- checkpoint (by the shell after every round; a restarted agent resumes from it) ---------
    def checkpoint(self) -> dict:
        """The state at the end of round ``done_round``: theta_i(k+1), W_i(T_c), counters. Nothing else survives
        a round (W_out's accumulators restart every round; the agent draws no random numbers)."""
        return {"round": self.done_round, "theta": self.theta.tobytes(), "W": self.W.tobytes(),
                "stats": dict(self.stats), "decisions": self.notes.state()}

    def restore(self, state: dict) -> None:
        self.theta = np.frombuffer(state["theta"], "<f8").reshape(self.theta0.shape).copy()
        self._new_W(np.frombuffer(state["W"], "<f8"))
        self.ws.dist = math.inf  # unknown: the first critic step measures it
        self.done_round = self.resumed_from = int(state["round"])
        self.r = RoundState(self.done_round, frozenset(), frozenset(), t=self.T_c)
        self.stats.update(state["stats"])
        self.notes.restore(state.get("decisions", []))

    # ---- what fits: pure checks, one per message kind (a misfit is rejected, counted and logged) ----------
    def check_round(self, msg: pr.RoundStart) -> str | None:
        if msg.round <= self.round:
            return "duplicate"
        # a later round than the next one is legitimate: a restarted agent resumes from its checkpoint, and an agent
        # counted out of round k (frozen past its lease) finds the coordinator has moved on; K is the last
        if msg.round > self.p.scenario.train.rounds:
            return "window"
        return None if self._agent_set(msg.live) and self._agent_set(msg.isolated) else "range"

    def check_live(self, msg: pr.Live) -> str | None:
        return None if self._agent_set(msg.live) else "range"

    def check_batch(self, msg: pr.Batch) -> str | None:
        return checks.batch(self.p, msg, self.round, self.r.batch is not None, self._path)

    def check_reward(self, msg: pr.Reward) -> str | None:
        return checks.reward(self.p, msg, self.i, self.round, self.r.reward is not None, self._path)

    def _agent_set(self, ids: list[int]) -> bool:
        return len(set(ids)) == len(ids) and all(1 <= j <= self.p.n for j in ids)

    # ---- round boundaries -------------------------------------------------------------------
    def on_round(self, msg: pr.RoundStart, now: float) -> list[Instruction]:
        new = self._left()  # the round before, if this agent left it unfinished (its Live never came)
        new = self.notes.round_start(msg.round, msg.reported) or new  # (and RoundStarts that never came)
        dead = frozenset(range(1, self.p.n + 1)) - frozenset(msg.live)
        self.r = rs = RoundState(msg.round, frozenset(msg.isolated), dead, dead, self.T_c, waiting_since=now)
        rs.plain = [self._mix_of(phase, rs.isolated, frozenset()) for phase in range(self.period)]
        self.inbox = {key: v for key, v in self.inbox.items() if key[0] >= msg.round}
        if self.i in dead:  # not live in this round (e.g. restarted during it): sit it out
            if msg.again and not self.notes.fresh:  # a re-request: the round started with it live, it never got that
                new = self.notes.stop(msg.round, -1) or new
            self._sit_out()
        else:
            new = self.notes.joined(msg.round, self.resumed_from) or new
            if self.notes.forced is not None:  # a replay: the run's decisions for this round
                rs.missing, rs.end = self.notes.force(msg.round, self.T_c)
        out = self._decided() if new or self.notes.pending else []  # unconfirmed decisions go again
        if self.i in dead:
            return out
        return out + [self._publish(self.keys.theta(self.i), pr.Theta, round=msg.round,
                                    theta=pr.Tensor.of(self.theta), W=pr.Tensor.of(self.W.reshape(self._W_shape)))]

    def on_live(self, msg: pr.Live, now: float) -> list[Instruction]:
        """Agents died during this round: drop their edges from the current step on."""
        if msg.round != self.round:
            return []
        dead = frozenset(range(1, self.p.n + 1)) - frozenset(msg.live)
        if dead <= self.r.dead:
            return []
        self.r.dead = self.r.dead | dead
        if self.i in dead:  # counted out (frozen past its lease): no actor step, no report this round
            out = self._decided() if self._left() else []
            self._sit_out()
            return out
        return self._advance(now)

    def _sit_out(self) -> None:
        self.r.t, self.done_round = self.T_c, self.round

    def _left(self) -> bool:
        """The current round ends here unfinished (counted out, or a later round began): note where."""
        rs = self.r
        return rs.k >= 0 and rs.t < self.T_c and self.done_round < rs.k and self.notes.stop(rs.k, rs.t)

    def _decided(self) -> list[Instruction]:
        """The agent's unconfirmed decisions, to the coordinator (agent.decisions)."""
        return [self._publish(self.keys.decision(self.i), pr.Decision, round=max(self.round, 0),
                              entries=self.notes.state())]

    # ---- the round's samples: the critic starts once both are in ------------------------------
    def on_batch(self, msg: pr.Batch, now: float) -> list[Instruction]:
        self.r.batch = msg
        self.r.prepared = self._critic_inputs(msg)  # while the reward is on its way (the envserver sends it next)
        return self._start_critic(now)

    def _critic_inputs(self, b: pr.Batch) -> list[tuple]:
        """Per step t of the round, what the critic step needs of the batch: (x_t, x'_t, eta_{c,t}, the bootstrap
        factor of z'_t, max_j ||x_j(z_t)||)."""
        sc, world = self.p.scenario, self.p.world
        X = features(self.p.feature_name, world, b.s.numpy(), b.a.numpy())
        X2 = features(self.p.feature_name, world, b.s2.numpy(), b.a2.numpy())
        x_max = (np.sqrt((X * X).sum(-1)).max(-1) * (1 + 1e-12)).tolist()  # a bound only: rounded up
        etas = [steps.step_size(t, sc.critic.eta_c, sc.critic.schedule, self.gamma) for t in range(self.T_c)]
        gamma_next = [0.0 if d else self.gamma for d in b.done.numpy().tolist()]  # no bootstrap after an episode's end
        return list(zip(X, X2, etas, gamma_next, x_max))

    def on_reward(self, msg: pr.Reward, now: float) -> list[Instruction]:
        self.r.reward = msg
        return self._start_critic(now)

    def _start_critic(self, now: float) -> list[Instruction]:
        rs = self.r
        if rs.batch is None or rs.reward is None or rs.t >= 0 or rs.end < 0:
            return []  # (end < 0: a replay of a round the run left before its critic started)
        if not self.p.scenario.critic.warm_start:  # the paper's analysis: every round's critic starts from W'(0)
            self._new_W(self.init.W0_flat)
            self.ws.dist = 0.0
        r = rs.reward.r.numpy().tolist()
        rs.critic = Critic([(x, x2, r_t, eta, g, x_max) for (x, x2, eta, g, x_max), r_t in zip(rs.prepared, r)],
                           started=now, acc=np.zeros(self.ws.size))
        rs.t, rs.waiting_since = 0, now
        return self._publish_W(self._mix(0)) + self._advance(now)

    # ---- the distributed critic step, eqs. (28a)-(28c) (what comes in: agent.receive) ---------------
    def _mix(self, t: int) -> Mix:
        """Agent i's row of the mixing matrix A(t): the schedule's Metropolis weights without the isolated, the
        dead and the neighbours given up on at step t (their weight goes to both diagonals)."""
        rs = self.r
        phase = (rs.k * self.T_c + t) % self.period
        gone = rs.missing.get(t) if rs.missing else None
        if rs.dead:
            gone = rs.dead | gone if gone else rs.dead
        if not gone:  # hot path: nobody dead or missing
            return rs.plain[phase]
        return self._mix_of(phase, rs.isolated, frozenset((min(self.i, j), max(self.i, j)) for j in gone if j != self.i))

    def _mix_of(self, phase: int, isolated: frozenset[int], missing: frozenset) -> Mix:
        key = (phase, isolated, missing)
        mix = self._mixes.get(key)
        if mix is None:
            row = self.p.schedule.mixing_row(self.i, phase, isolated, missing)
            mix = self._mixes[key] = Mix(row, tuple(j for j, _ in row if j != self.i),
                                         np.array([a for _, a in row]), [j for j, _ in row].index(self.i))
        return mix

    def _row(self, t: int) -> Row:
        return self._mix(t).row

    def _advance(self, now: float) -> list[Instruction]:
        """Every critic step whose W_j(t) are all in, then (after step T_c - 1) the actor step."""
        rs, out, inbox, end = self.r, [], self.inbox, self.r.end
        while 0 <= rs.t < end:
            t = rs.t
            mix = self._mix(t)
            nbrs = mix.nbrs
            key = (rs.k, t)
            got = inbox.get(key)
            if len(nbrs) == 1:  # the common row: one neighbour
                w = got.get(nbrs[0]) if got is not None else None
                if w is None:
                    break
                Ws, far = [w[0]], w[1]
            elif nbrs:
                if got is None or any(j not in got for j in nbrs):
                    break
                Ws, far = [got[j][0] for j in nbrs], max(got[j][1] for j in nbrs)  # far: the neighbours' distances
            else:
                Ws, far = [], 0.0
            if got is not None:
                del inbox[key]
            out += self._critic_step(t, mix, Ws, far, now)
        return out + self._after_steps(now)

    def _critic_step(self, t: int, mix: Mix, Ws: list[np.ndarray], far: float, now: float) -> list[Instruction]:
        """Critic step t, eqs. (28a)-(28c), with the neighbours' W_j(t) ``Ws`` (``far``: their largest distance from
        W(0)): W_i(t+1) straight into the frame it travels in, published to the neighbours of step t + 1."""
        rs, c = self.r, self.r.critic
        x, x2, r, eta, gamma_next, x_max = c.steps[t]
        self.stats["W_mixed"] += len(mix.nbrs)
        c.eta_sum += eta
        frame = self.frames.take(self.frame)
        delta = self.ws.step(frame.data, c.acc, self.W, Ws, mix.weights, mix.own_pos, x, x2, r, eta, self.gamma,
                             gamma_next, far, x_max)
        self.frame, self.W = frame, frame.data
        c.td_abs += abs(delta)
        rs.t, rs.waiting_since = t + 1, now
        if t == 0:
            c.first_done = now
        out = []
        if (rs.dead is not rs.dead0 or rs.missing) and self.notes.step(rs.k, t, rs.dead, rs.dead0, rs.missing.get(t)):
            out = self._decided()  # someone was mixed out (a death, a deadline): noted before the W it shaped
        if t + 1 < self.T_c:
            rs.mix_next = self._mix(t + 1)
            out += self._publish_W(rs.mix_next)
        return out

    def _after_steps(self, now: float) -> list[Instruction]:
        """After the critic's last step the actor step; a replay's round that the run left here, left."""
        rs = self.r
        if rs.t == self.T_c:
            return self._actor(now) if self.done_round < rs.k else []
        if rs.t == rs.end and self._left():  # (end < T_c)
            self._sit_out()
            return self._decided()
        return []

    def _publish_W(self, mix: Mix) -> list[Instruction]:
        """W_i(t) on the key of step t's phase: it reaches the neighbours of step t only. Step 0 publishes the W_i a
        round starts from, in a frame of its own (the one it sits in may still be in a resend buffer)."""
        rs = self.r
        if not mix.nbrs and not (self.notes.forced is not None and rs.plain[(rs.k * self.T_c + rs.t) % self.period].nbrs):
            return []  # nobody mixes it at this step (a replay publishes what a neighbour may have mixed in the run)
        self.stats["W_sent"] += 1
        self.seq += 1
        if rs.t == 0:
            self._new_W(self.W)
        return [Publish(self._W_keys[(rs.k * self.T_c + rs.t) % self.period],
                        self.frames.message(self.frame, rs.k, rs.t, self.seq))]

    def on_tick(self, ev: Tick, now: float) -> list[Instruction]:
        """The deadline of step t: neighbours whose W_j(t) has not come are mixed out of it."""
        waiting = self.waiting_for()
        if not waiting or now - self.r.waiting_since <= self.timeout:
            return []
        note = Notice(f"round {self.round} step {self.t}: no W from {sorted(waiting)} within {self.timeout:.1f} s; "
                      f"mixing without them")
        return [note] + self.give_up(self.t, waiting, now)

    def waiting_for(self) -> set[int]:
        """Neighbours whose W_j(t) the current step still needs."""
        rs = self.r
        if rs.critic is None or not 0 <= rs.t < self.T_c:
            return set()
        have = self.inbox.get((rs.k, rs.t), {})
        return {j for j in self._mix(rs.t).nbrs if j not in have}

    def give_up(self, step: int, agents: set[int], now: float) -> list[Instruction]:
        """Mix step ``step`` without ``agents`` (their weight stays on the diagonal)."""
        rs = self.r
        if step != rs.t:
            return []
        rs.missing[step] = rs.missing.get(step, frozenset()) | frozenset(agents)
        self.stats["missed"] += len(agents)
        rs.waiting_since = now
        return self._advance(now)

    # ---- the decentralized actor step, eqs. (29)-(31) -------------------------------------------
    def _actor(self, now: float) -> list[Instruction]:
        rs, c, sc, world = self.r, self.r.critic, self.p.scenario, self.p.world
        bs, ba = rs.batch.bs.numpy(), rs.batch.ba.numpy()
        if rs.k >= sc.actor.warmup:  # warm-up rounds evaluate the initial policy only
            W_out = steps.weighted_output(c.acc, c.eta_sum).reshape(self._W_shape)
            X = features(self.p.feature_name, world, bs, ba)
            Xa = action_features(self.p.feature_name, world, bs)
            valid = rs.batch.bm.numpy().astype(bool)  # the masks of the s_b (checked: the path's own)
            g = steps.actor_gradient(self.i, self.theta, W_out, X, Xa, valid, ba, self.init, sc.actor.estimator)
            tau = steps.entropy_temperature(rs.k, sc.actor.entropy,
                                            steps.entropy_rounds(sc.train.rounds, sc.actor.entropy_anneal))
            # the exploration term (an extension; tau = 0: eq. 31 exactly): theta_i and the batch only
            gH = steps.entropy_gradient(self.i, self.theta, Xa, valid, self.init) if tau > 0.0 else None
            self.theta = steps.actor_step(self.theta, self.theta0, g, sc.actor.eta_a, self.init.radius, gH, tau)
        self.done_round = rs.k
        resumed, self.resumed_from = self.resumed_from, -1
        return [Checkpoint(self.checkpoint()),  # the round is done: checkpoint, then report
                self._publish(self.keys.report(self.i), pr.Report, round=rs.k, td_error=c.td_abs / self.T_c,
                              critic_s=max(now - c.started, 0.0), missed=self.stats["missed"],
                              steps_s=max(now - c.first_done, 0.0) if c.first_done is not None else 0.0,
                              W_mixed=self.stats["W_mixed"], resumed_from=resumed, rejected=dict(self.rejected),
                              theta_digest=digest(self.theta), W_digest=digest(self.W), numerics=fingerprint(),
                              decisions=self.notes.report(rs.k))]
