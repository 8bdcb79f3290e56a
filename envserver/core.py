"""The envserver's sans-IO core: owns the world, the samplers, the evaluator, reward routing.

  Theta_i(k) from every agent -> Eval(k): J(theta(k)) (exact, or Monte Carlo), ||grad J||,
                                 consensus error of the W_i entering round k
  ... and RoundStart(k) (not final) -> Batch(k) to all, Reward_i(k) to agent i only,
                                 drawn from stream(seed, "env", k) so any process can redo them;
                                 then Checkpoint (the shell adds what it published, for a Resend).
The samples go out first and the evaluation of round k is deferred (``Defer(Evaluate(k))``): the agents' critic
steps need the batch, not J, so J is computed while they run. The samples do not depend on the evaluation.
Which theta_i a round used when an agent's theta_i(k) was not in (dead, or its Live came first) is timing's
decision: Eval(k).stale records it; ``dnpg sim --replay`` (``forced``) uses the run's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dnpg.envs import make_env
from dnpg.kernels.exact import consensus_error
from dnpg.model.env import EnvError
from dnpg.model.networks import in_critic_ball
from dnpg.wire import protocol as pr
from dnpg.wire.machine import Checkpoint, CoreBase, Defer, Finished, Instruction, Notice, Publish
from dnpg.wire.routes import agent_of, subscriptions
from dnpg.model.probe import fingerprint
from dnpg.model.problem import Problem
from dnpg.model.rng import stream
from dnpg.model.exact import ExactEvaluator
from envserver.sampler import monte_carlo_J
from envserver.sampler import PolicySampler, actor_batch, restart_chain


@dataclass(frozen=True)
class Evaluate:
    """The deferred evaluation of round k: J(theta(k)), ||grad J||, the consensus error of the W_i entering it."""
    k: int
    thetas: np.ndarray  # (N, m, d)
    Ws: np.ndarray  # (N_live, N, m, d)
    final: bool = False  # round k is the last (always evaluated, with its gradient)
    stale: dict | None = None  # agent (str) -> the round of the theta_i used instead of theta_i(k)


def eval_rule(train, exact: bool, mc_episodes: int, k: int, final: bool) -> tuple[int, int]:
    """(every, episodes): J every ``train.eval_every`` rounds, by default every round where J is exact and every
    max(1, K // 10) rounds for a Monte Carlo J, whose rounds between the first and the last then get a quarter of the
    episodes (at least 100): an evaluation of a PettingZoo env costs its episodes' steps (docs/environments.md)."""
    if train.eval_every is not None or exact:
        return train.eval_every or 1, mc_episodes
    full = final or k == 0
    return max(1, train.rounds // 10), mc_episodes if full else min(mc_episodes, max(100, mc_episodes // 4))


class EnvCore(CoreBase):
    def __init__(self, problem: Problem, run: str, mc_episodes: int | None = None, env=None, forced=None):
        super().__init__(run, "env")
        self.forced = forced  # a replay: the run's dnpg.wire.decisions.Decisions
        self.history: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # (i, k) -> a stale theta it needs
        self.keep = forced.thetas_needed() if forced is not None else set()
        self.p = problem
        self.env = env if env is not None else make_env(problem)  # the live env (dnpg.model.env's protocol)
        self.failed: str | None = None  # the env misbehaved: the run stops with this line
        self.reward_scale = getattr(problem.world, "reward_scale", 1.0)
        self.mc_episodes = mc_episodes or problem.scenario.train.mc_episodes
        self.evaluator = ExactEvaluator(problem.world, problem.feature_name, problem.init) \
            if problem.world.enumerable else None
        self.thetas: dict[int, dict[int, pr.Theta]] = {}
        self.starts: dict[int, pr.RoundStart] = {}
        self.live: dict[int, frozenset[int]] = {}  # round -> agents whose theta_i(k) it waits for
        # the latest theta_i, W_i of every agent: a dead agent's robot keeps executing its last policy
        self.last: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.last_round: dict[int, int] = {}
        self.evaluated: set[int] = set()
        self.evaluating: dict[int, Evaluate] = {}  # deferred: sampled first, evaluated next (checkpointed)
        self.sampled: set[int] = set()
        self._W0 = problem.init.W0_np
        self._theta0 = [problem.init.theta0_np(i) for i in range(1, problem.n + 1)]
        self.on_message.update({"theta": self.on_theta, "round": self.on_round, "live": self.on_live})
        self.checks.update({"theta": self.check_theta, "round": self.check_round, "live": self.check_live})
        self.on_event[Evaluate] = self.on_evaluate

    def subscriptions(self) -> list[str]:
        return subscriptions(self.keys, "env")

    # ---- checkpoint (after every sampled round; a restarted envserver resumes from it) ----------
    def checkpoint(self) -> dict:
        """The state after what was just published. An evaluation still deferred goes in with its inputs: a
        restarted envserver owes the coordinator that Eval (the agents already have the round's samples, so nobody
        publishes theta(k) again)."""
        keep = max(self.starts, default=0) - 1
        raw = lambda t: (t.tobytes(), list(t.shape))  # noqa: E731
        return {"last": {str(i): (th.tobytes(), W.tobytes()) for i, (th, W) in self.last.items()},
                "last_round": {str(i): k for i, k in self.last_round.items()},
                "evaluated": sorted(k for k in self.evaluated if k >= keep),
                "sampled": sorted(k for k in self.sampled if k >= keep),
                "evaluating": [(e.k, raw(e.thetas), raw(e.Ws), e.final, e.stale or {}) for e in self.evaluating.values()]}

    def restore(self, state: dict) -> None:
        init = self.p.init
        as_t = lambda b, shape: np.frombuffer(b, "<f8").reshape(shape).copy()  # noqa: E731
        self.last = {int(i): (as_t(th, init.W0_np.shape[1:]), as_t(W, init.W0_np.shape)) for i, (th, W) in state["last"].items()}
        self.last_round = {int(i): k for i, k in state["last_round"].items()}
        self.evaluated, self.sampled = set(state["evaluated"]), set(state["sampled"])
        self.evaluating = {e[0]: Evaluate(e[0], as_t(*e[1]), as_t(*e[2]), *e[3:]) for e in state.get("evaluating", [])}

    def resume(self) -> list[Instruction]:
        """What a restored envserver still owes: the deferred evaluations of its checkpoint."""
        return [Defer(e) for e in self.evaluating.values()]


    # ---- what fits: pure checks, one per message kind (shapes, agent ids, rounds, parameter balls) ---------
    def check_theta(self, msg: pr.Theta) -> str | None:
        init = self.p.init
        if msg.theta.shape != list(init.W0_np.shape[1:]) or msg.W.shape != list(init.W0_np.shape) \
                or msg.theta.dtype != "<f8" or msg.W.dtype != "<f8":
            return "shape"
        i = agent_of(msg.sender)
        if not 1 <= i <= self.p.n:
            return "sender"
        if msg.round > max(max(self.starts, default=-1), max(self.evaluated, default=-1)) + 1:
            return "window"  # theta_i(k) follows RoundStart(k), which may still be on its way here
        if self._done(msg.round) or i in self.thetas.get(msg.round, {}):
            return "duplicate"
        theta = np.frombuffer(msg.theta.data, "<f8") - self._theta0[i - 1].ravel()
        with np.errstate(over="ignore"):  # 1e300**2 = inf: out of the ball, as it should be
            far = not float(np.dot(theta, theta)) <= (init.radius * (1 + 1e-9)) ** 2
        if far or not in_critic_ball(msg.W.data, init):
            return "range"  # theta_i and W_i are projected onto their balls
        return None

    def check_round(self, msg: pr.RoundStart) -> str | None:
        if msg.round in self.starts:
            return "duplicate"
        if msg.round < max(self.starts, default=-1) or msg.round > self.p.scenario.train.rounds:
            return "window"  # a later round than the next is fine: a restarted envserver joins the current one
        return None if self._agent_set(msg.live, msg.isolated) else "range"

    def check_live(self, msg: pr.Live) -> str | None:
        return None if self._agent_set(msg.live) else "range"

    def _agent_set(self, ids: list[int], more: list[int] = ()) -> bool:
        return len(set(ids)) == len(ids) and all(1 <= j <= self.p.n for j in [*ids, *more])

    # ---- events ------------------------------------------------------------------------------
    def on_theta(self, msg: pr.Theta, now: float) -> list[Instruction]:
        i = agent_of(msg.sender)
        if msg.round >= self.last_round.get(i, -1):  # a dead agent's robot keeps this policy
            self.last[i], self.last_round[i] = (msg.theta.numpy(), msg.W.numpy()), msg.round
        if (i, msg.round) in self.keep:
            self.history[(i, msg.round)] = (msg.theta.numpy(), msg.W.numpy())
        self.thetas.setdefault(msg.round, {})[i] = msg
        return self._progress()

    def on_round(self, msg: pr.RoundStart, now: float) -> list[Instruction]:
        self.starts[msg.round] = msg
        self.live[msg.round] = frozenset(msg.live)
        for k in [k for k in self.starts if k < msg.round - 2]:  # keep the window small
            del self.starts[k]
            self.live.pop(k, None)
        return self._progress()

    def on_live(self, msg: pr.Live, now: float) -> list[Instruction]:
        if msg.round in self.live:
            self.live[msg.round] = self.live[msg.round] & frozenset(msg.live)
        return self._progress()

    def _done(self, k: int) -> bool:
        start = self.starts.get(k)
        return k in self.evaluated and (k in self.sampled or (start is not None and start.final))

    def _progress(self) -> list[Instruction]:
        if self.failed:
            return []
        try:
            return self._progress_rounds()
        except EnvError as e:
            return self._fail(str(e))

    def _fail(self, why: str) -> list[Instruction]:
        """The env broke (NaN in its state, an agent that joined mid-episode, ...): nothing is published for the
        round; the process stops with this line (exit 2). Finished rounds and checkpoints stay as they are."""
        self.failed = f"the env failed: {why}"
        return [Notice(self.failed), Finished(self.failed, 2)]

    def _progress_rounds(self) -> list[Instruction]:
        out: list[Instruction] = []
        later: list[Instruction] = []
        n = self.p.n
        for k in sorted(set(self.thetas) | set(self.live)):
            got = self.thetas.get(k, {})
            if self.forced is not None:  # a replay: the thetas the run's round used
                stale = self.forced.stale(k)
                got = {i: m for i, m in got.items() if i not in stale}
                if k not in self.starts or self._done(k) or len(got) + len(stale) < n:
                    continue
                old = {i: self.history.get((i, r), (self._theta0[i - 1], self._W0)) for i, r in stale.items()}
            else:
                if k not in self.starts or self._done(k) or not self.live[k] <= got.keys():
                    continue
                # agents out of round k (dead): their robots keep executing their last published policy
                old = {i: self.last.get(i, (self._theta0[i - 1], self._W0)) for i in range(1, n + 1) if i not in got}
                stale = {i: self.last_round.get(i, -1) for i in old}
            thetas = np.stack([got[i].theta.numpy() if i in got else old[i][0] for i in range(1, n + 1)])
            Ws = np.stack([got[i].W.numpy() if i in got else old[i][1] for i in range(1, n + 1)])
            if not self.starts[k].final and k not in self.sampled:
                out += self.sample_round(k, thetas)
                self.sampled.add(k)
            if k not in self.evaluated and k not in self.evaluating:  # over the agents of round k (not the dead)
                live_Ws = np.stack([got[i].W.numpy() for i in sorted(got)]) if old and got else Ws
                self.evaluating[k] = Evaluate(k, thetas, live_Ws, self.starts[k].final,
                                              {str(i): r for i, r in sorted(stale.items())})
                later.append(Defer(self.evaluating[k]))
            self.thetas.pop(k, None)
        return out + ([Checkpoint(self.checkpoint())] if out else []) + later

    def on_evaluate(self, ev: Evaluate, now: float) -> list[Instruction]:
        if ev.k in self.evaluated or self.failed:
            return []
        try:
            done = self.evaluate(ev.k, ev.thetas, ev.Ws, ev.final, ev.stale or {})
        except EnvError as e:
            return self._fail(f"round {ev.k}, evaluating J: {e}")
        self.evaluating.pop(ev.k, None)
        self.evaluated.add(ev.k)
        return [done, Checkpoint(self.checkpoint())]

    def evaluate(self, k: int, thetas: np.ndarray, Ws: np.ndarray, final: bool, stale: dict | None = None) -> Publish:
        cons = consensus_error(np.ascontiguousarray(Ws.reshape(len(Ws), -1)))
        sc = self.p.scenario
        every, episodes = eval_rule(sc.train, self.evaluator is not None, self.mc_episodes, k, final)
        if k % every and not final:  # not an evaluation round: no J
            return self._publish(self.keys.eval, pr.Eval, round=k, J=None, consensus_error=cons, numerics=fingerprint(),
                                 stale=stale or {})
        if self.evaluator is not None:
            if k % sc.train.grad_every == 0 or final:
                J, grad, pi = self.evaluator.J_and_grad(thetas)
                grad_norm = math.sqrt(float((grad * grad).sum()))
            else:
                (J, pi), grad_norm = self.evaluator.J_and_policies(thetas), None
            fwd = (1.0 - pi[:, self.p.world.start_index, 0]).tolist()
            J_star = float(self.evaluator.solver.optimal_values_np()[self.p.world.start_index]) if k == 0 else None
            return self._publish(self.keys.eval, pr.Eval, round=k, J=J, grad_norm=grad_norm, consensus_error=cons,
                                 forward_prob=fwd, J_star=J_star, numerics=fingerprint(), stale=stale or {})
        pol = PolicySampler(self.p.world, self.p.feature_name, self.p.init, thetas)
        mc = monte_carlo_J(self.env, pol, stream(sc.train.seed, "env", "mc", k), episodes=episodes)
        return self._publish(self.keys.eval, pr.Eval, round=k, J=mc.J, J_half_width=mc.half_width,
                             consensus_error=cons, numerics=fingerprint(), stale=stale or {})

    def sample_round(self, k: int, thetas: np.ndarray) -> list[Publish]:
        sc, world = self.p.scenario, self.p.world
        table = self.evaluator.local_policies(thetas) if self.evaluator is not None else None
        pol = PolicySampler(world, self.p.feature_name, self.p.init, thetas, table)
        rng = stream(sc.train.seed, "env", "round", k)
        try:
            cb = restart_chain(self.env, pol, sc.critic.T_c, rng)
            bs, ba, bm = actor_batch(self.env, pol, sc.actor.batch, rng)
        except EnvError as e:
            raise EnvError(f"round {k}, sampling: {e}") from None
        r = cb.r if self.reward_scale == 1.0 else cb.r / self.reward_scale  # the spec's rule (docs/environments.md)
        T = pr.Tensor.of
        out = [self._publish(self.keys.batch, pr.Batch, round=k, s=T(cb.s), a=T(cb.a), s2=T(cb.s2), a2=T(cb.a2),
                             done=T(cb.done.astype(np.int64)), bs=T(bs), ba=T(ba), bm=T(bm.astype(np.int64)))]
        for i in range(1, self.p.n + 1):  # private: r_i goes to agent i's key only
            out.append(self._publish(self.keys.reward(i), pr.Reward, round=k, agent=i, r=T(r[:, i - 1])))
        return out
