"""The compiled kernels (dnpg.kernels) against the paper's steps written plainly (tests/reference.py, torch): 1e-12
relative on random cases and over a whole run; the bound that skips the projection test changes no bit; exp / log /
pow within 2 ulp of libm. The exact evaluator's kernels: tests/test_kernels_exact.py; the bits across CPU paths:
tests/test_portable.py."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from agent import steps
from dnpg.kernels import actor as ka
from dnpg.kernels import critic as kc
from dnpg.kernels import mathlib as ml
from dnpg.model import networks as nw
from dnpg.model.features import action_features, features
from tests import reference as ref
from tests.numerics_common import M8, random_valid_actions


def rel(got, want) -> float:
    """max |got - want| / max |want|: the relative error of a whole array."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-300))


# ---- exp, log, pow -------------------------------------------------------------------------------
def _ulps(f, g, xs) -> float:
    worst = 0.0
    for x in xs:
        a, b = f(float(x)), g(float(x))
        if a != b:
            worst = max(worst, abs(a - b) / math.ulp(b))
    return worst


def test_exp_log_pow_are_within_two_ulp_of_libm():
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.uniform(-40, 40, 4000), rng.uniform(-745, 709, 4000), rng.uniform(-1e-9, 1e-9, 500),
                         [0.0, -0.0, 1.0, -1.0, 709.7, -744.0]])
    assert _ulps(ml.exp_, math.exp, xs) <= 2
    ys = np.concatenate([rng.uniform(0, 3, 4000), np.exp(rng.uniform(-700, 700, 4000)), 1 + rng.uniform(-1e-7, 1e-7, 500),
                         [1.0, 2.0, 0.5, 5e-324, 1.7e308]])
    assert _ulps(ml.log_, math.log, ys) <= 2
    for x, y in ((96.0, -0.55), (32.0, -0.75), (2.0, 10.0), (1e6, -0.6)):
        assert ml.power(x, y) == pytest.approx(x ** y, rel=5e-16)
    assert math.isnan(ml.exp_(math.nan)) and ml.exp_(-math.inf) == 0.0 and ml.exp_(math.inf) == math.inf
    assert ml.exp_(800.0) == math.inf and ml.exp_(-800.0) == 0.0 and 0 < ml.exp_(-740.0) < 1e-300
    assert ml.log_(0.0) == -math.inf and math.isnan(ml.log_(-1.0)) and ml.log_(math.inf) == math.inf
    assert ml.log_(1.0) == 0.0 and ml.exp_(0.0) == 1.0


# ---- the critic step ---------------------------------------------------------------------------------
def _kernel_step(ws: steps.CriticStep, row, Ws, own_j, xx, r, eta, gamma, gamma_next, far=math.inf,
                 x_max=math.inf):
    """steps.CriticStep.step on a (row, {j: W_j}) case as the reference takes it: (W_i(t+1), delta, acc)."""
    size = ws.size
    out, acc = np.empty(size), np.zeros(size)
    own = Ws[own_j].numpy().reshape(-1)
    nbrs = [np.frombuffer(Ws[j].numpy().tobytes()) for j, _ in row if j != own_j]  # read-only, as received
    pos = [j for j, _ in row].index(own_j)
    x, x2 = np.ascontiguousarray(xx[:, :, 0].numpy()), np.ascontiguousarray(xx[:, :, 1].numpy())
    delta = ws.step(out, acc, own, nbrs, np.array([a for _, a in row]), pos, x, x2, r, eta, gamma, gamma_next, far,
                    x_max)
    return out, delta, acc


def test_critic_step_matches_the_papers_step(problem):
    """CriticStep.step (the kernel) == ref.critic_step to 1e-12 (W_i(t+1) and delta) for rows of 1 to 6 terms with
    the agent at every place, inside and outside the projection radius, with and without the bootstrap term;
    W_i,out's accumulator gets exactly eta W_i(t)."""
    init = problem("path-3-2-1").init
    N, m, d = init.W0.shape
    ws = steps.CriticStep(init)
    rng = np.random.default_rng(0)
    randn = lambda *shape: torch.from_numpy(rng.standard_normal(shape))  # noqa: E731
    projected = kept = 0
    worst = 0.0
    for it in range(240):
        k = 1 + it % 6
        members = sorted(rng.choice(np.arange(1, N + 1), size=k, replace=False).tolist())
        own = members[it % k]
        weights = rng.random(k) + 0.1
        row = [(j, float(a)) for j, a in zip(members, weights / weights.sum())]
        scale = (0.0, 0.01, 1.0, 30.0)[it % 4]
        Ws = {j: init.W0 + 0.01 * randn(N, m, d) + scale * randn(N, m, d) for j in members}
        xx = randn(N, d, 2)
        xx = (xx / xx.norm(dim=1, keepdim=True)).contiguous()
        r, eta, gnext = float(randn(1)), (1.0, 0.01, 50.0)[it % 3], (0.9, 0.0)[it % 2]
        want, d_want = ref.critic_step(row, Ws, own, xx, r, eta, 0.9, init, gnext)
        got, d_got, acc = _kernel_step(ws, row, Ws, own, xx, r, eta, 0.9, gnext)
        # delta against the size of its terms (it is a difference of Q values: cancellation is the TD error's nature)
        q_size = abs(r) + float(ref.critic_q(Ws[own], xx[:, :, 0], init).abs()) + float(ref.critic_q(Ws[own], xx[:, :, 1],
                                                                                              init).abs())
        worst = max(worst, rel(got, want.numpy().reshape(-1)), abs(d_got - d_want) / q_size)
        assert np.array_equal(acc, eta * Ws[own].numpy().reshape(-1))
        moved = not np.allclose(want.numpy(), ref.consensus_mix(row, Ws).numpy(), rtol=0, atol=1e-6) and \
            float((want - init.W0).square().sum((1, 2)).sqrt().max()) >= init.radius * (1 - 1e-9)
        projected += moved
        kept += not moved
    assert worst <= 1e-12, worst
    assert projected > 20 and kept > 20  # both branches of the projection were exercised


def test_projection_bound_changes_no_bit(problem):
    """With the neighbours' distances and max ||x_j|| given, the kernel skips the projection test whenever its bound
    proves it unnecessary -- and gives the same bits as always testing, along a chain of steps that drifts from the
    initialisation to the sphere and is projected there; the bound always holds."""
    init = problem("path-3-2-1").init
    N, m, d = init.W0.shape
    skip, always = steps.CriticStep(init), steps.CriticStep(init)
    rng = np.random.default_rng(1)
    W = init.W0_flat.copy()
    dist = lambda w: float(np.sqrt(((w - init.W0_flat).reshape(N, -1) ** 2).sum(1)).max())  # noqa: E731
    measured = projected = 0
    for it in range(600):
        nb = ref.project_blocks(torch.from_numpy(W.reshape(N, m, d) + (0.02 if it < 300 else 3.0)
                                                 * rng.standard_normal((N, m, d))), init).numpy().reshape(-1)
        xx = rng.standard_normal((2, N, d))
        xx /= np.sqrt((xx * xx).sum(-1, keepdims=True))
        x, x2 = np.ascontiguousarray(xx[0]), np.ascontiguousarray(xx[1])
        nb_ro = np.frombuffer(nb.tobytes())
        r, eta = float(rng.standard_normal()), (5.0 if it < 300 else 500.0)
        outs = []
        for ws, far, x_max in ((skip, dist(nb), 1.0), (always, math.inf, math.inf)):
            out, acc = np.empty(W.size), np.zeros(W.size)
            delta = ws.step(out, acc, W, [nb_ro], np.array([0.5, 0.5]), 0, x, x2, r, eta, 0.9, 0.9, far, x_max)
            outs.append((out, delta))
        assert outs[0][1] == outs[1][1] and np.array_equal(outs[0][0], outs[1][0])
        W = outs[0][0]
        assert skip.dist >= dist(W) * (1 - 1e-12)  # the bound holds
        measured += skip.dist <= init.radius * (1 + 2e-9) and it >= 300
        projected += dist(W) >= init.radius * (1 - 1e-9)
    assert projected > 10 and measured > 10


def test_ball_distance_is_the_largest_block_distance(problem):
    """ball_distance = max_j ||W_j - W(0)_j||; a NaN or an inf anywhere makes it fail every radius test."""
    init = problem("path-3-2-1").init
    N = init.n_agents
    rng = np.random.default_rng(2)
    for scale in (0.0, 1e-3, 1.0, 1e3):
        W = init.W0_flat + scale * rng.standard_normal(init.W0_flat.size)
        want = np.sqrt(((W - init.W0_flat).reshape(N, -1) ** 2).sum(1)).max()
        assert nw.ball_distance(W.tobytes(), init) == pytest.approx(want, rel=1e-14, abs=1e-300)
    for bad in (math.nan, math.inf, -math.inf):
        for at in (0, init.W0_flat.size // 2, init.W0_flat.size - 1):
            W = init.W0_flat.copy()
            W[at] = bad
            assert not nw.ball_distance(W.tobytes(), init) <= 1e300 and not nw.in_critic_ball(W.tobytes(), init)


# ---- the actor ------------------------------------------------------------------------------------------------
def test_actor_kernels_match_the_papers_steps(problem):
    """policy / local_policies, actor_gradient (paper and baseline estimators), entropy_gradient and actor_step (the
    kernels, via agent.steps) == the torch specification to 1e-12, at near-uniform and near-deterministic thetas."""
    p = problem("path-3-2-1", M8)
    init, w = p.init, p.world
    rng = np.random.default_rng(3)
    s = w.states[rng.choice(w.n_states, 40)]
    a = random_valid_actions(w, s, rng)
    X, Xa, valid = features(p.feature_name, w, s, a), action_features(p.feature_name, w, s), w.valid(s)
    tX, tXa, tv, ta = torch.from_numpy(X), torch.from_numpy(Xa), torch.from_numpy(valid), torch.from_numpy(a)
    worst: dict[str, float] = {}
    for sigma in (0.0, 1.0, 6.0):
        thetas = init.W0.numpy() + sigma * rng.standard_normal(init.W0.shape)
        W_out = init.W0.numpy() + 2.0 * rng.standard_normal(init.W0.shape)
        table = ka.local_policies(thetas, Xa, valid, init.b_np, init.scale)
        for i in range(1, p.n + 1):
            k = i - 1
            th = torch.from_numpy(thetas[k])
            want_pi = ref.policy(th, tXa[:, k], tv[:, k], init.b[k], init.scale).numpy()
            worst["policy"] = max(worst.get("policy", 0), rel(table[k], want_pi))
            assert (table[k][~valid[:, k]] == 0).all()
            for est in ("paper", "baseline"):
                g = steps.actor_gradient(i, thetas[k], W_out, X, Xa, valid, a, init, est)
                want = ref.actor_gradient(i, th, torch.from_numpy(W_out), tX, tXa, tv, ta, init, est)
                worst[est] = max(worst.get(est, 0), rel(g, want.numpy()))
            gH = steps.entropy_gradient(i, thetas[k], Xa, valid, init)
            want = ref.entropy_gradient(th, tXa[:, k], tv[:, k], init.b[k], init.scale)
            if sigma > 0:  # at theta(0) the policies are near-uniform: the entropy gradient is near 0
                worst["entropy"] = max(worst.get("entropy", 0), rel(gH, want.numpy()))
            g = rng.standard_normal(thetas[k].shape)
            for eta_a in (1e-3, 1e3):  # inside the ball, and projected onto it
                step = steps.actor_step(thetas[k], init.theta0(i).numpy(), g, eta_a, init.radius, gH, 0.01)
                want = ref.actor_step(th, init.theta0(i), torch.from_numpy(g) + 0.01 * torch.from_numpy(gH), eta_a,
                                      init.radius)
                worst["step"] = max(worst.get("step", 0), rel(step, want.numpy()))
    assert max(worst.values()) <= 1e-12, worst


# ---- a whole run --------------------------------------------------------------------------------------------------
class _ReferenceCriticStep(steps.CriticStep):
    """CriticStep with the kernel replaced by ref.critic_step (torch, the paper's step as written)."""

    def step(self, out, acc, own, nbrs, weights, own_pos, x, x2, r, eta, gamma, gamma_next, far, x_max=math.inf):
        shape = self.init.W0.shape
        others = iter(nbrs)
        Ws = {l: torch.from_numpy(np.array(own if l == own_pos else next(others))).reshape(shape)
              for l in range(len(weights))}
        xx = torch.stack([torch.from_numpy(x), torch.from_numpy(x2)], -1).contiguous()
        new, delta = ref.critic_step(list(enumerate(weights.tolist())), Ws, own_pos, xx, r, eta, gamma, self.init,
                                     gamma_next)
        acc += eta * own
        out[:] = new.numpy().reshape(-1)
        return delta


def _reference_actor(monkeypatch):
    t = torch.from_numpy
    monkeypatch.setattr(steps, "CriticStep", _ReferenceCriticStep)
    monkeypatch.setattr(steps, "actor_gradient", lambda i, th, W, X, Xa, v, a, init, est: ref.actor_gradient(
        i, t(th), t(W), t(X), t(Xa), t(v), t(a), init, est).numpy())
    monkeypatch.setattr(steps, "entropy_gradient", lambda i, th, Xa, v, init: ref.entropy_gradient(
        t(th), t(Xa[:, i - 1].copy()), t(v[:, i - 1].copy()), init.b[i - 1], init.scale).numpy())
    monkeypatch.setattr(steps, "actor_step", lambda th, th0, g, eta_a, radius, gH=None, tau=0.0: ref.actor_step(
        t(th), t(th0), t(g) + (tau * t(gH) if gH is not None and tau > 0 else 0.0), eta_a, radius).numpy())


def test_a_50_round_run_matches_the_papers_steps(problem, tmp_path, monkeypatch):
    """dnpg sim for 50 rounds with the kernels and with the torch specification in their place: J of every round,
    every theta_i and W_i agree to 1e-12 relative (the same samples are drawn: no sampled action moved)."""
    from agent import core as agent_core
    from dnpg.run.serial import run_serial
    p = problem("path-3-2-1", M8, "train.rounds=50", "critic.T_c=20", "actor.warmup=5", "actor.batch=16")
    captured: dict[str, dict] = {"kernel": {}, "reference": {}}
    real = agent_core.AgentCore.checkpoint
    name = "kernel"

    def keep(self):
        state = real(self)
        captured[name][self.i] = state
        return state
    monkeypatch.setattr(agent_core.AgentCore, "checkpoint", keep)
    J = {}
    for name in ("kernel", "reference"):
        if name == "reference":
            _reference_actor(monkeypatch)
        summary = run_serial(p, tmp_path / name, progress=False)
        rows = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        J[name] = [r["J"] for r in rows] + [summary["J_final"]]
    c1, c2 = captured["kernel"], captured["reference"]
    assert len(J["kernel"]) == 51 and rel(J["kernel"], J["reference"]) <= 1e-12
    assert abs(J["kernel"][-1] - J["kernel"][0]) > 0.005  # the actor steps were taken: the policy moved
    assert sorted(c1) == sorted(c2) == list(range(1, 7))
    for i in c1:
        for field in ("theta", "W"):
            a, b = np.frombuffer(c1[i][field]), np.frombuffer(c2[i][field])
            assert rel(a, b) <= 1e-12, (i, field, rel(a, b))
    assert any(c1[i]["W"] != c2[i]["W"] for i in c1)  # two implementations, not one twice
