"""The exploration term of the actor step (agent.steps.entropy_gradient / entropy_temperature, docs/learning.md):
its definition against autograd, its schedule, its config validation, and (slow) that it escapes the 3-2-1 trap."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agent import steps
from tests import reference as ref
from dnpg.model.features import action_features
from tests.e2e import dnpg
from tests.numerics_common import M8, ev321, moving_thetas  # noqa: F401 (fixtures)


def _mean_entropy(theta, Xa, valid, b_i, scale):
    """(1/|B|) sum_b H(pi_i(.|s_b)) from the definition, state by state over the valid actions only (the reference
    that autograd differentiates)."""
    f = ref.actor_logits(theta, Xa, b_i, scale)
    total = 0.0
    for b in range(Xa.shape[0]):
        pi = torch.softmax(f[b][valid[b]], dim=-1)
        total = total - (pi * pi.log()).sum()
    return total / Xa.shape[0]


@pytest.fixture(scope="module")
def states321(ev321):
    p, _ = ev321
    w = p.world
    rng = np.random.default_rng(21)
    s = w.states[rng.choice(w.n_states, 40)]  # robots with 1, 2 and 3 valid actions
    return p, action_features(p.feature_name, w, s), w.valid(s)  # numpy, as the agent has them


def test_entropy_gradient_is_the_gradient_of_the_mean_policy_entropy(states321, moving_thetas):
    """agent.steps.entropy_gradient (the kernel) equals autograd of the mean entropy from its definition, and a small
    step along it raises the entropy."""
    p, Xa_np, valid_np = states321
    init = p.init
    Xa, valid = torch.from_numpy(Xa_np), torch.from_numpy(valid_np)
    assert {int(v) for v in valid.sum(-1).unique()} == {1, 2, 3}
    for i in range(1, p.n + 1):
        k = i - 1
        th = torch.from_numpy(moving_thetas[k])
        g = torch.from_numpy(steps.entropy_gradient(i, moving_thetas[k], Xa_np, valid_np, init))
        auto = torch.func.grad(_mean_entropy)(th, Xa[:, k], valid[:, k], init.b[k], init.scale)
        assert g.shape == th.shape and float(auto.abs().max()) > 1e-6
        torch.testing.assert_close(g, auto, rtol=1e-9, atol=1e-18)
        # a small step along it raises the mean entropy (first order: by about eps ||g||^2)
        eps = 1e-3 / float(g.norm())
        h0, h1 = (float(_mean_entropy(t, Xa[:, k], valid[:, k], init.b[k], init.scale)) for t in (th, th + eps * g))
        assert h1 - h0 == pytest.approx(eps * float(g.square().sum()), rel=1e-2)


def test_entropy_gradient_vanishes_at_the_uniform_policy(problem):
    """With the onehot features, a theta whose rows have no action part gives equal logits for every action
    (pi_i uniform, entropy maximal): the gradient is exactly 0 although psi_i is not."""
    p = problem("path-3-2-1", "model.features=onehot", M8)
    w, init = p.world, p.init
    nv = w.n_agents * w.n_nodes
    th = init.theta0(2).clone()
    th[:, nv:] = 0.0
    th[:, :nv] = th[:, :nv].abs()  # every neuron active
    s = w.states[:25]
    Xa_np, valid_np = action_features(p.feature_name, w, s), w.valid(s)
    Xa, valid = torch.from_numpy(Xa_np)[:, 1], torch.from_numpy(valid_np)[:, 1]
    assert float(ref.psi(th, Xa, init.b[1], init.scale).abs().max()) > 0
    pi = ref.policy(th, Xa, valid, init.b[1], init.scale)
    assert torch.allclose(pi, valid.double() / valid.sum(-1, keepdim=True), rtol=0, atol=1e-15)
    g = steps.entropy_gradient(2, th.numpy(), Xa_np, valid_np, init)
    assert float(np.abs(g).max()) <= 1e-17


def test_entropy_rounds_is_a_fraction_of_the_run():
    assert steps.entropy_rounds(1000, 0.3) == 300 and steps.entropy_rounds(1000, 0.6) == 600
    assert steps.entropy_rounds(4000, 0.6) == 2400 and steps.entropy_rounds(8, 0.6) == 5
    assert steps.entropy_rounds(0, 0.6) == 1 == steps.entropy_rounds(1, 0.3)


def test_entropy_temperature_anneals_linearly_to_zero():
    assert steps.entropy_temperature(0, 0.01, 300) == 0.01
    assert steps.entropy_temperature(150, 0.01, 300) == pytest.approx(0.005, rel=1e-15)
    assert steps.entropy_temperature(299, 0.01, 300) == pytest.approx(0.01 / 300, rel=1e-12)
    assert steps.entropy_temperature(300, 0.01, 300) == 0.0 == steps.entropy_temperature(5000, 0.01, 300)
    assert all(steps.entropy_temperature(k, 0.0, 300) == 0.0 for k in range(0, 400, 7))
    taus = [steps.entropy_temperature(k, 0.02, 100) for k in range(120)]
    assert all(a >= b for a, b in zip(taus, taus[1:])) and taus[0] == 0.02


@pytest.mark.parametrize("override,word", [("actor.entropy=-0.01", "entropy"), ("actor.entropy_anneal=0", "entropy_anneal"),
                                           ("actor.entropy=hot", "entropy")])
def test_bad_exploration_config_is_one_line_exit_2(tmp_path, override, word):
    p = dnpg("sim", "scenarios/path-1-1.toml", "--out", str(tmp_path / "x"), "--set", override, check=False, timeout=60)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and word in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_exploration_escapes_the_3_2_1_trap_of_seed_3(tmp_path):
    """3-2-1 seed 3 with the built-in defaults: the paper's actor step (entropy 0) is caught in the coordination
    trap (gap > 10% after 1000 rounds); with the entropy bonus the same seed ends within 2% of J*."""
    gaps = {}
    for name, sets in (("paper", ["--set", "actor.entropy=0"]), ("dnpg", [])):
        out = tmp_path / name
        dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(out), "--set", "train.seed=3",
             "--set", "train.eval_every=100", *sets, "--quiet", timeout=1800)
        gaps[name] = json.loads((out / "summary.json").read_text())["gap"]
    assert gaps["paper"] > 0.10 and gaps["dnpg"] < 0.02, gaps
