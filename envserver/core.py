"""The envserver's sans-IO core: owns the world, the samplers, the evaluator, reward routing.

  Theta_i(k) from every agent -> Eval(k): J(theta(k)) (exact, or Monte Carlo), ||grad J||,
                                 consensus error of the W_i entering round k
  ... and RoundStart(k) (not final) -> Batch(k) to all, Reward_i(k) to agent i only,
                                 drawn from stream(seed, "env", k) so any process can redo them.
"""
from __future__ import annotations

import torch

from dnpg import protocol as pr
from dnpg.emit import Emitter, Out
from dnpg.problem import Problem
from dnpg.rng import stream
from envserver.evaluator import ExactEvaluator, monte_carlo_J
from envserver.sampler import PolicySampler, actor_batch, restart_chain


class EnvCore(Emitter):
    def __init__(self, problem: Problem, run: str, mc_episodes: int | None = None):
        super().__init__(run, "env")
        self.p = problem
        self.mc_episodes = mc_episodes or problem.scenario.train.mc_episodes
        self.evaluator = ExactEvaluator(problem.world, problem.feature_name, problem.init) \
            if problem.world.enumerable else None
        self.thetas: dict[int, dict[int, pr.Theta]] = {}
        self.starts: dict[int, pr.RoundStart] = {}
        self.evaluated: set[int] = set()
        self.sampled: set[int] = set()
        self.rejected: dict[str, int] = {}  # misfit messages (the shell shares its counter here)

    def subscriptions(self) -> list[str]:
        return [self.keys.round, self.keys.stop, self.keys.theta("*")]


    def handle(self, msg: pr.Header) -> list[Out]:
        if isinstance(msg, pr.Theta):
            init = self.p.init
            if msg.theta.shape != list(init.W0.shape[1:]) or msg.W.shape != list(init.W0.shape):
                self.rejected["shape"] = self.rejected.get("shape", 0) + 1
                return []
            if msg.round > max(self.starts, default=0) + 1:
                self.rejected["window"] = self.rejected.get("window", 0) + 1
                return []
            i = int(msg.sender.split("/")[1])
            if msg.round not in self.evaluated:
                self.thetas.setdefault(msg.round, {})[i] = msg
        elif isinstance(msg, pr.RoundStart):
            self.starts[msg.round] = msg
        else:
            return []
        return self._progress()

    def _progress(self) -> list[Out]:
        out: list[Out] = []
        n = self.p.n
        for k in sorted(self.thetas):
            got = self.thetas[k]
            if len(got) < n or k not in self.starts:
                continue
            thetas = torch.stack([got[i].theta.torch() for i in range(1, n + 1)])
            Ws = torch.stack([got[i].W.torch() for i in range(1, n + 1)])
            table = None
            if k not in self.evaluated:
                ev, table = self.evaluate(k, thetas, Ws)
                out.append(ev)
                self.evaluated.add(k)
            if not self.starts[k].final and k not in self.sampled:
                out += self.sample_round(k, thetas, table)
                self.sampled.add(k)
            del self.thetas[k]
        return out

    def evaluate(self, k: int, thetas: torch.Tensor, Ws: torch.Tensor) -> tuple[Out, torch.Tensor | None]:
        cons = float(((Ws - Ws.mean(0)) ** 2).flatten(1).sum(1).mean().sqrt())
        sc = self.p.scenario
        if k % sc.train.eval_every and not self.starts[k].final:  # not an evaluation round: no J
            return self._out(self.keys.eval, pr.Eval, round=k, J=None, consensus_error=cons), None
        if self.evaluator is not None:
            if k % sc.train.grad_every == 0 or self.starts[k].final:
                J, grad, pi = self.evaluator.J_and_grad(thetas)
                grad_norm = float(grad.norm())
            else:
                (J, pi), grad_norm = self.evaluator.J_and_policies(thetas), None
            fwd = (1.0 - pi[:, self.p.world.start_index, 0]).tolist()
            msg = self._out(self.keys.eval, pr.Eval, round=k, J=J, grad_norm=grad_norm,
                            consensus_error=cons, forward_prob=fwd)
            return msg, pi
        mc = monte_carlo_J(self.p.world, self.p.feature_name, self.p.init, thetas,
                           stream(sc.train.seed, "env", "mc", k), episodes=self.mc_episodes)
        return self._out(self.keys.eval, pr.Eval, round=k, J=mc.J, J_half_width=mc.half_width,
                         consensus_error=cons), None

    def sample_round(self, k: int, thetas: torch.Tensor, table: torch.Tensor | None) -> list[Out]:
        sc, world = self.p.scenario, self.p.world
        if table is None and self.evaluator is not None:
            table = self.evaluator.local_policies(thetas).detach()
        pol = PolicySampler(world, self.p.feature_name, self.p.init, thetas, table)
        rng = stream(sc.train.seed, "env", "round", k)
        cb = restart_chain(world, pol, sc.critic.T_c, rng)
        bs, ba = actor_batch(world, pol, sc.actor.batch, rng)
        T = pr.Tensor.of
        out = [self._out(self.keys.batch, pr.Batch, round=k, s=T(cb.s), a=T(cb.a), s2=T(cb.s2), a2=T(cb.a2),
                         bs=T(bs), ba=T(ba))]
        for i in range(1, self.p.n + 1):  # private: r_i goes to agent i's key only
            out.append(self._out(self.keys.reward(i), pr.Reward, round=k, agent=i, r=T(cb.r[:, i - 1])))
        return out
