"""The path-network world (ALGORITHM.md section 1): reward rule, enumeration, tables, scenario files, user DAGs."""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from dnpg.model.config import EnvConfig, load_scenario
from dnpg.model.problem import Problem
from dnpg.model.exact import ExactEvaluator, JointSolver, optimal_J, uniform_J
from dnpg.model.world import PathNetwork

SCENARIOS = sorted((Path(__file__).resolve().parent.parent / "scenarios").glob("*.toml"))


def world(nodes, edges, starts, dest="d", **kw) -> PathNetwork:
    return PathNetwork(EnvConfig(nodes=nodes, edges=edges, destination=dest, starts=starts, **kw))


def both_steps(w: PathNetwork, s, a):
    """world.step on one joint state (1-D path) and as a batch of one (2-D path): they must agree."""
    s, a = np.asarray(s), np.asarray(a)
    n1, r1 = w.step(s, a)
    n2, r2 = w.step(s[None], a[None])
    assert np.array_equal(n1, n2[0]) and np.array_equal(r1, r2[0])
    return n1, r1


# nodes a b d; edges a->b (action 1 at a), a->d (action 2 at a), b->d (action 1 at b)
ABD = (["a", "b", "d"], [("a", "b"), ("a", "d"), ("b", "d")])


def test_reward_rule_on_hand_made_cases():
    """Rewards: stay or move alone -r_cost; p >= 2 on one edge -r_cost - (p/N) r_collision; at the destination 0; entering it costs."""
    w = world(*ABD, starts=["a", "a", "b"], r_cost=0.3, r_collision=0.7)  # N = 3, non-default constants
    A, B, D = 0, 1, 2
    # robots 1, 2 share a->b, robot 3 stays at b
    nxt, r = both_steps(w, [A, A, B], [1, 1, 0])
    assert nxt.tolist() == [B, B, B]
    np.testing.assert_array_equal(r, [-0.3 - 2 / 3 * 0.7, -0.3 - 2 / 3 * 0.7, -0.3])
    # different edges out of the same node, and b->d: everyone alone (moving into d costs)
    nxt, r = both_steps(w, [A, A, B], [1, 2, 1])
    assert nxt.tolist() == [B, D, D]
    np.testing.assert_array_equal(r, [-0.3, -0.3, -0.3])
    # two robots share b->d, the third already at d: it gets 0 and does not count in p
    nxt, r = both_steps(w, [B, B, D], [1, 1, 0])
    assert nxt.tolist() == [D, D, D]
    np.testing.assert_array_equal(r, [-0.3 - 2 / 3 * 0.7, -0.3 - 2 / 3 * 0.7, 0.0])
    # two robots both staying at a: staying never collides
    _, r = both_steps(w, [A, A, D], [0, 0, 0])
    np.testing.assert_array_equal(r, [-0.3, -0.3, 0.0])
    # everyone at the destination: 0 forever
    nxt, r = both_steps(w, [D, D, D], [0, 0, 0])
    assert nxt.tolist() == [D, D, D] and r.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError):
        w.step(np.array([D, A, A]), np.array([1, 0, 0]))  # no edge out of the destination
    with pytest.raises(ValueError):
        w.step(np.array([[B, A, A]]), np.array([[2, 0, 0]]))  # b has a single edge


def test_reward_rule_with_the_paper_constants(problem):
    """On 1-1 (N = 6, r_cost = r_collision = 0.5): movers sharing the edge get -0.5 - (p/6) 0.5, stayers -0.5, all six -1."""
    w = problem("path-1-1").world
    b1, d = w.cfg.nodes.index("b1"), w.cfg.nodes.index("d")
    nxt, r = both_steps(w, [b1] * 6, [1, 1, 0, 0, 0, 0])
    assert nxt.tolist() == [d, d, b1, b1, b1, b1]
    np.testing.assert_allclose(r, [-0.5 - 2 / 6 * 0.5] * 2 + [-0.5] * 4, rtol=0, atol=1e-15)
    _, r = both_steps(w, [b1] * 6, [1] * 6)
    np.testing.assert_allclose(r, [-1.0] * 6, rtol=0, atol=1e-15)
    _, r = both_steps(w, [b1] + [d] * 5, [1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(r, [-0.5, 0, 0, 0, 0, 0])
    _, r = both_steps(w, [b1] * 6, [0] * 6)
    np.testing.assert_array_equal(r, [-0.5] * 6)


def test_actions_follow_declared_edge_order(problem):
    """Local action 0 = stay, k = the k-th outgoing edge in declaration order; the destination has only 'stay'."""
    w = problem("path-3-2-1").world
    ix = {n: k for k, n in enumerate(w.cfg.nodes)}
    assert w.a_max == 3
    assert w.succ[ix["b2"]].tolist() == [ix["b2"], ix["c1"], ix["c2"]]
    assert w.succ[ix["b1"]].tolist() == [ix["b1"], ix["c1"], -1]
    assert w.succ[ix["d"]].tolist() == [ix["d"], -1, -1]
    assert w.n_actions[ix["d"]] == 1 and w.n_actions[ix["b2"]] == 3
    assert w.start.tolist() == [ix[s] for s in ["b1", "b2", "b3", "b1", "b2", "b3"]]


@pytest.mark.parametrize("name,count", [("path-1-1", 64), ("path-3-2-1", 1296)])
def test_state_enumeration_and_index(problem, name, count):
    """n_states is 64 / 1296, states are distinct and reachable per robot, and state_index inverts states."""
    w = problem(name).world
    assert w.n_states == count and w.states.shape == (count, w.n_agents)
    assert len({tuple(s) for s in w.states.tolist()}) == count
    for i, reach in enumerate(w.reachable_nodes):
        assert set(w.states[:, i].tolist()) == set(reach.tolist())
    assert np.array_equal(w.state_index(w.states), np.arange(count))
    assert w.start_index == w.state_index(w.start) and np.array_equal(w.states[w.start_index], w.start)


@pytest.mark.parametrize("name", ["path-1-1", "path-3-2-1"])
def test_tables_agree_with_step(problem, name):
    """world.tables: next/rbar/valid of sampled (s, joint a) equal world.step (mean reward); moves raise the potential."""
    w = problem(name).world
    t = w.tables
    rng = np.random.default_rng(0)
    S, JA = t.next.shape
    assert (S, JA) == (w.n_states, w.a_max ** w.n_agents)
    si, ai = rng.integers(S, size=3000), rng.integers(JA, size=3000)
    s, a = w.states[si], w.joint_actions[ai]
    ok = (a < w.n_actions[s]).all(1)
    assert np.array_equal(t.valid[si, ai], ok) and ok.any() and (~ok).any()
    nxt, r = w.step(s[ok], a[ok])
    assert np.array_equal(t.next[si[ok], ai[ok]], w.state_index(nxt))
    np.testing.assert_allclose(t.rbar[si[ok], ai[ok]], r.mean(1), rtol=0, atol=1e-15)
    moved = (a[ok] > 0).any(1)
    assert (t.potential[t.next[si[ok], ai[ok]]][moved] > t.potential[si[ok]][moved]).all()
    assert np.array_equal(t.next[si[ok], ai[ok]][~moved], si[ok][~moved])


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_every_shipped_scenario_loads_and_validates(path):
    """Every scenarios/*.toml loads, validates, and builds world, features, init and topology schedule (a PettingZoo
    env's after its probe: dnpg.envs.probe)."""
    from dnpg.envs.probe import resolve
    sc = resolve(load_scenario(path), in_process=True)
    assert sc.name == path.stem
    p = Problem(sc)
    assert p.world.n_agents == sc.n_agents >= 1
    assert p.world.n_states >= 1 if sc.env.kind == "path" else p.world.n_states is None
    assert p.d >= 1 and p.init.W0.shape == (sc.n_agents, sc.model.m, p.d)
    assert p.schedule is not None
    # the resolved configuration round-trips through TOML
    assert type(sc).model_validate(tomllib.loads(sc.to_toml())) == sc


def test_paper_scenarios_are_shipped():
    """scenarios/ ships the paper's two networks, 1-1 and 3-2-1."""
    assert {"path-1-1.toml", "path-3-2-1.toml"} <= {p.name for p in SCENARIOS}


def test_user_diamond_dag_works(dense):
    """A user DAG (4-node diamond, 2 robots) builds its tables and gets J* = (1-g)(-0.5)(1+g) (split and go) and an exact uniform J."""
    w = world(["s", "l", "r", "d"], [("s", "l"), ("s", "r"), ("l", "d"), ("r", "d")], starts=["s", "s"])
    assert w.n_states == 16 and w.a_max == 3
    t = w.tables
    assert t.next.shape == (16, 9)
    g = w.gamma
    assert optimal_J(w) == pytest.approx((1 - g) * -0.5 * (1 + g), abs=1e-12)
    valid = w.valid(w.states).transpose(1, 0, 2)
    pi = valid / valid.sum(-1, keepdims=True)
    V, _ = dense(w, pi)
    assert uniform_J(w) == pytest.approx(V[w.start_index], abs=1e-12)
    assert uniform_J(w) < optimal_J(w)
    # the neural machinery runs on it too
    from dnpg.model import networks as nw
    from dnpg.model.features import feature_dim
    d = feature_dim("onehot", w)
    init = nw.shared_init(2, 4, d, 0.55, 10.0, np.random.default_rng(0))
    ev = ExactEvaluator(w, "onehot", init)
    J, grad, _ = ev.J_and_grad(init.W0.clone())
    assert uniform_J(w) - 0.01 < J < optimal_J(w) and grad.shape == init.W0.shape


def test_layered_user_dag_with_uneven_depths():
    """A 3-layer user DAG with a skip edge and 3 robots: the level solver equals plain value iteration of J*."""
    w = world(["b1", "b2", "c1", "c2", "e", "d"],
              [("b1", "c1"), ("b1", "d"), ("b2", "c1"), ("b2", "c2"), ("c1", "e"), ("c2", "e"), ("e", "d")],
              starts=["b1", "b2", "b2"], gamma=0.8)
    t, g = w.tables, w.gamma
    V = np.zeros(w.n_states)
    for _ in range(400):
        V = np.where(t.valid, (1 - g) * t.rbar + g * V[t.next], -np.inf).max(1)
    np.testing.assert_allclose(JointSolver(w).optimal_values().numpy(), V, rtol=0, atol=1e-12)
