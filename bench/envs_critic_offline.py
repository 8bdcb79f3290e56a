"""What limits learning on simple_spread, offline: the DNPG critic's advantages against Monte Carlo ones, as a function
of the data, the feature map and the step size; the best linear TD fit (LSTD) of the same features; J of simple
hand-written policies (what a policy class can reach). JSON lines out.

    python bench/envs_critic_offline.py collect --transitions 100000 --out DIR   # a uniform-policy restart chain
    python bench/envs_critic_offline.py mc --states 40 --reps 24 --out DIR       # Monte Carlo advantages at 40 states
    python bench/envs_critic_offline.py td --out DIR --beta 0.9 --eta 1.0 --m 16 --T 30000 100000
    python bench/envs_critic_offline.py lstd --out DIR --state-part linear quadratic
    python bench/envs_critic_offline.py policies fixed nearest centroid

``td`` runs the consensus TD step of eqs. (28a-c) (numpy, the critic of Section IV-A: m neurons per block, (mN)^-p,
fixed signs, W(0) ~ N(0, I/d); the matchings schedule's mixing weights; no projection: the ball is never reached
here) on the stored chain, with the features [sqrt(1 - beta^2) u (x) c_j(a_j), beta u] (beta = 0: vector-centered;
0.9: vector-split), and reports, per agent i, the correlation over (state, action) of its critic advantage
Q_i(s, a_i) - mean_a Q_i (block i only: the other blocks do not read a_i) with the Monte Carlo advantage of the mean
reward, and the correlation of the critic's state value with the Monte Carlo one. The Monte Carlo advantages: from a
copy of the env at each state (T ~ Geometric(1 - gamma) uniform steps from a reset), every agent i and action a_i,
``--reps`` rollouts with the others uniform, common random numbers across (i, a_i), returns in the agents' reward units
(r / R). MPE-specific (copies mpe2's world); the uniform policy is the initial policy's near-uniform stand-in.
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
N, A, G = 3, 5, 0.9


def problem():
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    return Problem(resolve(load_scenario(ROOT / "scenarios" / "mpe-simple-spread.toml"), in_process=True))


def collect(a):
    from dnpg.envs import make_env
    from envserver.sampler import UniformPolicy, restart_chain
    p = problem()
    env, rng, out = make_env(p), np.random.default_rng(1), []
    for _ in range(a.transitions // 1000):
        out.append(restart_chain(env, UniformPolicy(), 1000, rng))
    cat = lambda k: np.concatenate([getattr(b, k) for b in out])  # noqa: E731
    np.savez(a.out / "chain.npz", s=cat("s"), a=cat("a"), s2=cat("s2"), a2=cat("a2"), r=cat("r") / p.world.reward_scale,
             done=cat("done"))


def mc(a):
    from _spread import clone_spread
    from mpe2 import simple_spread_v4
    p = problem()
    kw, names, R = p.scenario.env.kwargs, list(p.world.agents), p.world.reward_scale
    rng = np.random.default_rng(2)

    def rollout(e, first, r):
        ret, disc, act = np.zeros(N), 1.0, first
        while e.agents:
            _, rew, _, _, _ = e.step({nm: int(act[j]) for j, nm in enumerate(names)})
            ret += disc * np.array([rew[nm] for nm in names]) / R
            disc *= G
            act = r.integers(0, A, N)
        return (1 - G) * ret

    states, Q = [], []
    for k in range(a.states):
        e = simple_spread_v4.parallel_env(**kw)
        e.reset(seed=int(rng.integers(1 << 30)))
        while (T := int(rng.geometric(1 - G)) - 1) >= kw.get("max_cycles", 25):
            pass
        for _ in range(T):
            e.step({nm: int(x) for nm, x in zip(names, rng.integers(0, A, N))})
        q = np.zeros((N, A, N))  # (agent i whose action is set, its action, reward of agent j)
        for rep in range(a.reps):
            base = np.random.default_rng(10_000 * k + rep).integers(0, A, N)
            for i in range(N):
                for ai in range(A):
                    rr = np.random.default_rng(99_000_000 + 10_000 * k + rep)  # common random numbers
                    rr.integers(0, A, N)
                    joint = base.copy()
                    joint[i] = ai
                    q[i, ai] += rollout(clone_spread(e, kw), joint, rr)
        states.append(e.state().astype(np.float64))
        Q.append(q / a.reps)
    np.savez(a.out / "mc.npz", s=np.array(states), Q=np.array(Q))


class Feats:
    def __init__(self, p, beta: float):
        self.C, self.S, self.beta = p.world.center, p.world.scale, beta
        c = np.eye(A) - 1.0 / A
        self.code = c / np.linalg.norm(c, axis=1, keepdims=True)

    def u(self, s):
        u = np.concatenate([(s - self.C) / self.S, np.ones((len(s), 1))], 1)
        return u / np.linalg.norm(u, axis=1, keepdims=True)

    def __call__(self, s, a):
        u = self.u(s)
        x = (u[:, None, :, None] * self.code[a][:, :, None, :]).reshape(len(s), N, -1)
        if self.beta > 0:
            x = np.concatenate([np.sqrt(1 - self.beta ** 2) * x,
                                self.beta * np.broadcast_to(u[:, None, :], (len(s), N, u.shape[1]))], 2)
        return x


def td(a):
    from topologies.schedule import matchings
    p = problem()
    data, ref = dict(np.load(a.out / "chain.npz")), dict(np.load(a.out / "mc.npz"))
    ft = Feats(p, a.beta)
    rng = np.random.default_rng(a.seed)
    d = ft(data["s"][:1], data["a"][:1]).shape[-1]
    sb = (a.m * N) ** -a.p * rng.choice([-1.0, 1.0], size=(N, a.m))
    W = np.repeat((rng.standard_normal((N, a.m, d)) / np.sqrt(d))[None], N, 0)  # (agent, block, m, d)
    mix = [matchings(N).weights_at(t) for t in range(2)]
    t0, done_T = time.monotonic(), 0
    for T in sorted(a.T):
        for lo in range(done_T, T, 2000):
            hi = min(T, lo + 2000)
            X, X2 = ft(data["s"][lo:hi], data["a"][lo:hi]), ft(data["s2"][lo:hi], data["a2"][lo:hi])
            for t in range(hi - lo):
                pre, pre2 = np.einsum("ijrd,jd->ijr", W, X[t]), np.einsum("ijrd,jd->ijr", W, X2[t])
                q, q2 = (sb * np.maximum(pre, 0)).sum((1, 2)), (sb * np.maximum(pre2, 0)).sum((1, 2))
                delta = q - (1 - G) * data["r"][lo + t] - (0.0 if data["done"][lo + t] else G) * q2
                grad = (sb * (pre > 0))[..., None] * X[t][None, :, None, :]
                W = np.einsum("ik,kjrd->ijrd", mix[(lo + t) % 2], W) - a.eta * delta[:, None, None, None] * grad
        done_T = T
        st, Qm = ref["s"], ref["Q"].mean(-1)
        corr = []
        for i in range(N):
            adv = np.stack([(sb[i] * np.maximum(np.einsum("rd,bd->br", W[i, i], ft(st, np.full((len(st), N), c))[:, i]),
                                                0)).sum(-1) for c in range(A)], 1)
            corr.append(float(np.corrcoef((adv - adv.mean(1, keepdims=True)).ravel(),
                                          (Qm[:, i] - Qm[:, i].mean(1, keepdims=True)).ravel())[0, 1]))
        v = (sb[None] * np.maximum(np.einsum("jrd,bjd->bjr", W[0], ft(st, np.zeros((len(st), N), int))), 0)).sum((1, 2))
        print(json.dumps({"kind": "td", "beta": a.beta, "eta_c": a.eta, "m": a.m, "transitions": T, "adv_corr": corr,
                          "adv_corr_mean": float(np.mean(corr)), "V_corr": float(np.corrcoef(v, Qm[:, 0].mean(-1))[0, 1]),
                          "s": time.monotonic() - t0}), flush=True)


def lstd(a):
    p = problem()
    data, ref = dict(np.load(a.out / "chain.npz")), dict(np.load(a.out / "mc.npz"))
    ft = Feats(p, 0.0)

    def phi(s, act, part):
        u = ft.u(s)
        parts = [(u[:, :, None] * ft.code[act[:, j]][:, None, :]).reshape(len(s), -1) for j in range(N)] + [u]
        if part == "quadratic":
            z = u[:, :-1]
            iu = np.triu_indices(z.shape[1])
            parts.append((z[:, :, None] * z[:, None, :])[:, iu[0], iu[1]])
        return np.concatenate(parts, 1)

    for part in a.state_part:
        for T in a.T:
            P, P2 = phi(data["s"][:T], data["a"][:T], part), phi(data["s2"][:T], data["a2"][:T], part)
            gn = np.where(data["done"][:T], 0.0, G)[:, None]
            w = np.linalg.solve(P.T @ (P - gn * P2) / T + 1e-5 * np.eye(P.shape[1]),
                                P.T @ ((1 - G) * data["r"][:T].mean(1)) / T)
            st, Qm, corr = ref["s"], ref["Q"].mean(-1), []
            for i in range(N):
                qa = []
                for c in range(A):
                    act = np.zeros((len(st), N), int)
                    act[:, i] = c
                    qa.append(phi(st, act, part) @ w)
                qa = np.stack(qa, 1)
                corr.append(float(np.corrcoef((qa - qa.mean(1, keepdims=True)).ravel(),
                                              (Qm[:, i] - Qm[:, i].mean(1, keepdims=True)).ravel())[0, 1]))
            v = phi(st, np.zeros((len(st), N), int), part) @ w
            print(json.dumps({"kind": "lstd", "state_part": part, "transitions": T, "adv_corr": corr,
                              "adv_corr_mean": float(np.mean(corr)),
                              "V_corr": float(np.corrcoef(v, Qm[:, 0].mean(-1))[0, 1])}), flush=True)


def policies(a):
    from envs_learning import ScriptedSpread
    from dnpg.envs import make_env
    from dnpg.model.rng import stream
    from envserver.sampler import monte_carlo_J
    p = problem()
    env, obs = make_env(p), 4 + 2 * N + 4 * (N - 1)

    class Heading(ScriptedSpread):  # the scripted policy's steering, toward other targets
        def __init__(self, mode):
            super().__init__(N)
            self.mode = mode

        def targets(self, s):
            o = s.reshape(N, obs)
            pos = o[:, 2:4]
            marks = pos[0] + o[0, 4:4 + 2 * N].reshape(N, 2)
            if self.mode == "fixed":  # agent i -> landmark i: a policy linear in the state (relative positions)
                return marks
            if self.mode == "nearest":  # every agent to its nearest landmark (no coordination)
                return marks[((pos[:, None] - marks[None]) ** 2).sum(-1).argmin(1)]
            if self.mode == "centroid":  # the landmarks' centroid: what a landmark-symmetric linear policy heads for
                return np.repeat(marks.mean(0, keepdims=True), N, 0)
            return super().targets(s)

    for mode in a.modes:
        mcj = monte_carlo_J(env, Heading(mode), stream(0, "bench", "pol", mode), episodes=a.episodes)
        print(json.dumps({"kind": "policy", "policy": mode, "J": mcj.J, "half_width": mcj.half_width,
                          "episodes": mcj.episodes}), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("collect", "mc", "td", "lstd", "policies"):
        s = sub.add_parser(name)
        s.add_argument("--out", type=Path, default=Path("runs/critic-offline"))
        if name == "collect":
            s.add_argument("--transitions", type=int, default=100_000)
        if name == "mc":
            s.add_argument("--states", type=int, default=40)
            s.add_argument("--reps", type=int, default=24)
        if name in ("td", "lstd"):
            s.add_argument("--T", type=int, nargs="+", default=[10_000, 30_000, 100_000])
        if name == "td":
            s.add_argument("--beta", type=float, default=0.9)
            s.add_argument("--eta", type=float, default=1.0)
            s.add_argument("--m", type=int, default=16)
            s.add_argument("--p", type=float, default=0.55)
            s.add_argument("--seed", type=int, default=0)
        if name == "lstd":
            s.add_argument("--state-part", nargs="+", default=["linear", "quadratic"])
        if name == "policies":
            s.add_argument("modes", nargs="*", default=["scripted", "fixed", "nearest", "centroid"])
            s.add_argument("--episodes", type=int, default=800)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    {"collect": collect, "mc": mc, "td": td, "lstd": lstd, "policies": policies}[a.cmd](a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
