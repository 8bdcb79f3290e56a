"""How good is the critic on simple_spread? Its advantages against Monte Carlo advantages, JSON out.

    python bench/envs_critic.py [--rounds 150] [--states 12] [--reps 24] [--set section.key=value ...]

Trains ``dnpg sim`` on scenarios/mpe-simple-spread.toml for ``--rounds`` rounds with the actor held still
(``actor.warmup`` past the end: the policy stays theta(0), the near-uniform one) and the given --set, then, at
``--states`` states drawn like the actor batch's (T ~ Geometric(1-gamma) steps of a rollout from a reset),
compares agent 1's critic advantage A_1(s, a) = Q_1(s, a, a_-1) - mean_a Q_1 (averaged over the other agents'
sampled actions) with a Monte Carlo one: ``--reps`` rollouts of every action from a copy of the env's state, with
common random numbers across the five actions, returns in the agents' reward units (divided by the spec's reward
scale). Prints the correlation of the two over every (state, action), their spreads, and the states' values.
MPE-specific: the env's state is copied through mpe2's world (positions, velocities, step count).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _spread import clone_spread, critic_q  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=150)
    ap.add_argument("--states", type=int, default=12)
    ap.add_argument("--reps", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    import tempfile

    import dnpg.run.serial as serial
    from agent.core import AgentCore
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    from dnpg.model.features import features
    from dnpg.model.problem import Problem
    from envserver.sampler import PolicySampler
    from mpe2 import simple_spread_v4

    agents: list[AgentCore] = []

    class Kept(AgentCore):  # the run's agents, to read their critics afterwards
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            agents.append(self)

    serial.AgentCore = Kept
    sets = [f"train.rounds={a.rounds}", f"actor.warmup={a.rounds + 1}", "train.eval_every=1000000",
            "train.mc_episodes=20", f"train.seed={a.seed}", *a.sets]
    p = Problem(resolve(load_scenario(ROOT / "scenarios" / "mpe-simple-spread.toml", sets), in_process=True))
    kw = p.scenario.env.kwargs
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as td:
        serial.run_serial(p, td, progress=False)
    train_s = time.monotonic() - t0
    thetas = np.stack([ag.theta for ag in agents])
    pol, R, g = PolicySampler(p.world, p.feature_name, p.init, thetas), p.world.reward_scale, p.world.gamma
    names, n = list(p.world.agents), p.n
    masks = np.ones((1, n, p.world.a_max), dtype=bool)
    rng = np.random.default_rng(a.seed + 1)

    def act(env, r):
        return pol.act(env.state().astype(np.float64)[None], masks, r)[0]

    def rollout(env, first, r) -> np.ndarray:
        ret, disc, act_now = np.zeros(n), 1.0, first
        while env.agents:
            _, rew, _, _, _ = env.step({nm: int(act_now[j]) for j, nm in enumerate(names)})
            ret += disc * np.array([rew[nm] for nm in names]) / R
            disc *= g
            if env.agents:
                act_now = act(env, r)
        return (1 - g) * ret

    mc_adv, cr_adv, values = [], [], []
    for k in range(a.states):
        env = simple_spread_v4.parallel_env(**kw)
        env.reset(seed=int(rng.integers(1 << 30)))
        for _ in range(min(int(rng.geometric(1 - g)) - 1, kw.get("max_cycles", 25) - 1)):
            env.step({nm: int(x) for nm, x in zip(names, act(env, rng))})
        st = env.state().astype(np.float64)[None]
        q_mc, q_cr = np.zeros(p.world.a_max), np.zeros(p.world.a_max)
        for a1 in range(p.world.a_max):
            ret, crit = [], []
            for rep in range(a.reps):
                r = np.random.default_rng(10_000 * k + rep)  # common random numbers across agent 1's actions
                e2 = clone_spread(env, kw)
                joint = act(e2, r)
                joint[0] = a1
                ret.append(rollout(e2, joint, r)[0])
                crit.append(float(critic_q(agents[0].W, features(p.feature_name, p.world, st, joint[None]), p.init)[0]))
            q_mc[a1], q_cr[a1] = np.mean(ret), np.mean(crit)
        mc_adv.append(q_mc - q_mc.mean())
        cr_adv.append(q_cr - q_cr.mean())
        values.append([float(q_mc.mean()), float(q_cr.mean())])
    m, c = np.concatenate(mc_adv), np.concatenate(cr_adv)
    print(json.dumps({"rounds": a.rounds, "sets": a.sets, "states": a.states, "reps": a.reps, "train_s": train_s,
                      "corr": float(np.corrcoef(m, c)[0, 1]), "mc_adv_std": float(m.std()),
                      "critic_adv_std": float(c.std()), "values_mc_critic": values,
                      "mc_adv": [x.round(5).tolist() for x in mc_adv], "critic_adv": [x.round(5).tolist() for x in cr_adv]},
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
