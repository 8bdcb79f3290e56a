"""The PettingZoo adapter on small envs written for the tests (tests/toyenvs.py): the protocol it implements, the spec
its probe writes, the samplers and Monte Carlo J on episodes that end, and every bad input (one line, exit 2)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tests import reference as ref

from dnpg.envs.pettingzoo import PettingZooEnv
from dnpg.envs.probe import probe, resolve
from dnpg.errors import UserError
from dnpg.model.config import PettingZooConfig, scenario_from_dict
from dnpg.model.env import EnvError
from dnpg.model.features import features
from dnpg.model.problem import Problem
from dnpg.model.rng import stream
from envserver.sampler import UniformPolicy, actor_batch, monte_carlo_J, restart_chain, visitation_states
from tests.e2e import dnpg

CORRIDOR = "tests.toyenvs:corridor"


def corridor(**kw) -> PettingZooEnv:
    return PettingZooEnv(CORRIDOR, kw, 0.9)


def scenario_file(tmp_path, name="toy", factory=CORRIDOR, kwargs=None, extra="", **env):
    """A scenario file of a toy env, as a user writes one: [env] kind, factory, kwargs (and [train] for short runs)."""
    kw = ", ".join(f"{k} = {json.dumps(v)}" for k, v in (kwargs or {}).items())
    more = "".join(f"{k} = {json.dumps(v)}\n" for k, v in env.items())
    text = (f'[env]\nkind = "pettingzoo"\nfactory = "{factory}"\nkwargs = {{ {kw} }}\n{more}'
            f"[train]\nrounds = 4\nmc_episodes = 50\n[critic]\nT_c = 10\n[actor]\nbatch = 8\nwarmup = 1\n{extra}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def one_line_exit_2(p, needle: str) -> None:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in p.stderr, p.stderr


# ---- the protocol --------------------------------------------------------------------------------
def test_adapter_steps_lanes_with_absorbing_agents_masks_and_episode_ends():
    """Lanes are instances of the env; possible_agents order; an agent done before the others is absorbing (reward
    0, action 0 only); the episode ends when every agent is done; masks from infos; each lane's episode is seeded
    from dnpg's stream (same stream, same episodes)."""
    env = corridor(n=2, length=2, horizon=50)
    assert env.agents == ["walker_0", "walker_1"] and env.n_actions.tolist() == [3, 3] and env.state_dim == 3
    lanes = np.arange(3)
    env.reset(lanes, stream(0, "t", "reset"))
    s = env.states(lanes)
    assert s.shape == (3, 3) and s.dtype == np.float64 and (s[:, 2] == 0).all()
    m = env.masks(lanes)
    assert m.shape == (3, 2, 3) and np.array_equal(m[..., 1], s[:, :2] > 0)  # "left" only away from 0
    other = corridor(n=2, length=2, horizon=50)
    other.reset(lanes, stream(0, "t", "reset"))
    assert np.array_equal(other.states(lanes), s)  # the seeds come from the stream
    # lane 0: walker_0 walks right until it is done; walker_1 stays
    env.reset(np.array([0]), stream(1, "t"))
    while env.lane[0]["active"][0]:
        out = env.step(np.array([0]), np.array([[2, 0]]))
        assert not out.ended[0]
    assert out.terminated[0].tolist() == [True, False] and out.rewards[0, 0] < 0  # its last step still costs
    assert env.masks(np.array([0]))[0, 0].tolist() == [True, False, False]  # absorbing: action 0 only
    out = env.step(np.array([0]), np.array([[0, 0]]))
    assert out.rewards[0, 0] == 0.0 and out.rewards[0, 1] == -1.0 and out.terminated[0, 0]
    while not env.settled(np.array([0]))[0]:
        out = env.step(np.array([0]), np.array([[0, 2]]))
    assert out.ended[0] and env.masks(np.array([0]))[0, :, 0].all()
    with pytest.raises(ValueError):
        env.step(np.array([0]), np.array([[0, 0]]))  # an ended episode needs a reset


def test_observations_state_and_truncation():
    """state = "observations": the agents' observations concatenated (a done agent's frozen); truncation ends an
    episode like termination."""
    env = PettingZooEnv(CORRIDOR, {"n": 2, "horizon": 3, "length": 1000}, 0.9, state="observations")
    lane = np.array([0])
    env.reset(lane, stream(0, "t"))
    assert env.state_dim == 4 and env.mode == "observations"
    for _ in range(3):
        out = env.step(lane, np.array([[2, 2]]))
    assert out.truncated[0].all() and out.ended[0] and not out.terminated[0].any()
    assert PettingZooEnv(CORRIDOR, {"no_state": True}, 0.9).mode == "observations"  # no state(): observations


def test_probe_writes_a_deterministic_spec_and_the_envserver_checks_it():
    cfg = PettingZooConfig(kind="pettingzoo", factory=CORRIDOR, kwargs={"n": 3})
    spec = probe(cfg)
    assert spec == probe(cfg)  # seeded from dnpg's stream: the same spec every time
    assert spec["agents"] == ["walker_0", "walker_1", "walker_2"] and spec["n_actions"] == [3, 3, 3]
    assert spec["state_dim"] == 4 and spec["masks"] is True and spec["reward_scale"] == 2.5
    assert all(math.isfinite(c) for c in spec["center"]) and all(v > 0 for v in spec["scale"])
    sc = resolve(scenario_from_dict({"env": cfg.model_dump()}, "toy"), in_process=True)
    p = Problem(sc)
    assert p.n == 3 and p.feature_name == "vector-split" and p.d == (4 + 1) * (3 + 1)
    from dnpg.envs import make_env
    make_env(p)  # matches
    data = sc.model_dump(mode="json")
    data["env"]["spec"]["state_dim"] = 5
    data["env"]["spec"]["center"].append(0.0)
    data["env"]["spec"]["scale"].append(1.0)
    with pytest.raises(UserError, match="a state of 4 floats, but the features expect 5"):
        make_env(Problem(scenario_from_dict(data, "toy")))


def test_vector_features_are_unit_norm_and_zero_sum_over_actions():
    """vector-centered: ||x_j|| = 1; the features of an agent's actions sum to zero (every actor neuron is active for
    some action); agents with fewer actions use only their own codes; numpy only."""
    cfg = {"kind": "pettingzoo", "factory": CORRIDOR, "kwargs": {"n": 2}}
    p = Problem(resolve(scenario_from_dict({"env": cfg}, "toy"), in_process=True))
    rng = np.random.default_rng(0)
    s = rng.normal(size=(7, p.world.state_dim)) * 3
    for a in range(3):
        x = features("vector-centered", p.world, s, np.full((7, 2), a))
        assert np.allclose(np.sqrt((x * x).sum(-1)), 1.0, atol=1e-15)
    total = sum(features("vector-centered", p.world, s, np.full((7, 2), a)) for a in range(3))
    assert np.abs(total).max() < 1e-15


# ---- samplers and Monte Carlo on episodes that end -------------------------------------------------
def test_restart_chain_restarts_after_an_episodes_last_transition():
    """After the last transition of an episode (done = 1) the chain restarts from a fresh reset; s2 of that
    transition is the episode's final state."""
    env = corridor(n=2, length=1000, horizon=3)
    cb = restart_chain(env, UniformPolicy(), 200, stream(0, "t", "chain"))
    t, t2 = cb.s[:, 2], cb.s2[:, 2]  # the step count is part of the state
    assert np.array_equal(cb.done, t2 == 3) and cb.done.sum() > 10
    nxt = cb.s[1:, 2]
    assert (nxt[cb.done[:-1]] == 0).all()  # after an episode's end: a new episode
    assert ((nxt == t2[:-1]) | (nxt == 0)).all()  # else the chain goes on, or restarts with 1 - gamma
    assert (cb.a2[cb.done] == 0).all()


def test_visitation_draw_is_exact_for_episodes_that_end():
    """The actor batch's states: T ~ Geometric(1 - gamma) on {0, 1, ..}, redrawn when the episode ends within T
    steps, so s_T has the normalised discounted visitation law: here P(t) = g^t (1-g) / (1 - g^H), t < H."""
    H, g, n = 4, 0.9, 6000
    env = corridor(n=1, length=1000, horizon=H)
    s, m = visitation_states(env, UniformPolicy(), n, stream(0, "t", "nu"))
    got = np.bincount(s[:, 1].astype(int), minlength=H + 1) / n
    want = np.array([g ** t * (1 - g) / (1 - g ** H) for t in range(H)] + [0.0])
    assert got[H] == 0.0  # never the final state of an episode
    assert 0.5 * np.abs(got - want).sum() < 0.03, (got, want)  # TV; its sampling noise is about 0.01 here
    sb, ab, mb = actor_batch(env, UniformPolicy(), 64, stream(1, "t"))
    assert sb.shape == (64, 2) and np.take_along_axis(mb, ab[..., None], -1).all()


def test_monte_carlo_J_is_the_episodic_objective():
    """One agent paying 1 per step for H steps (the episode is truncated): J = (1-g) sum_{t<H} g^t (-1) = -(1-g^H),
    whatever the policy; waves of max_lanes episodes."""
    env = corridor(n=1, length=1000, horizon=5)
    mc = monte_carlo_J(env, UniformPolicy(), stream(0, "t", "mc"), episodes=40)
    assert mc.J == pytest.approx(-(1 - 0.9 ** 5), abs=1e-15) and mc.half_width < 1e-12 and env.max_lanes < 40


def test_a_short_sim_on_a_toy_env_learns_nothing_wrong(tmp_path):
    """dnpg sim on a toy env end to end: a summary with a Monte Carlo J and its interval, no exact J*."""
    f = scenario_file(tmp_path, kwargs={"n": 2, "length": 3, "horizon": 6})
    dnpg("sim", str(f), "--out", str(tmp_path / "run"), "--quiet")
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["J_star"] is None and s["gap"] is None and s["J_final_half_width"] > 0 and s["states"] is None
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1, 2, 3]


# ---- bad input: one line, exit 2, nothing half-started -----------------------------------------
BAD = [
    ("tests.no_such_module:make", {}, "module 'tests.no_such_module' does not import", ("sim", "run")),
    ("tests.toyenvs:nope", {}, "has no 'nope'", ()),
    ("tests.toyenvs:NOT_CALLABLE", {}, "is a int, not callable", ()),
    ("tests.toyenvs:raises", {}, "raised RuntimeError: the simulator could not start", ()),
    ("tests.toyenvs:aec_env", {}, "not a PettingZoo ParallelEnv (an AECEnv", ("run",)),
    ("tests.toyenvs:not_an_env", {}, "returned a dict, not a PettingZoo ParallelEnv", ()),
    (CORRIDOR, {"actions": "box"}, "continuous (Box) actions", ("sim",)),
    (CORRIDOR, {"actions": "multidiscrete"}, "multi-discrete (MultiDiscrete) actions", ()),
    (CORRIDOR, {"join": True}, "agents that join within an episode are not supported", ("run",)),
    (CORRIDOR, {"nan_after": 0}, "the env's state holds NaN or inf", ()),
    (CORRIDOR, {"nan_after": 0, "nan_in": "reward"}, "the reward of agent 'walker_0' is nan", ()),
    (CORRIDOR, {"big_state": True}, "the env's state changed size", ()),
]


@pytest.mark.parametrize("factory, kwargs, needle, cmds", BAD)
def test_bad_env_is_one_line_exit_2_before_anything_starts(tmp_path, factory, kwargs, needle, cmds):
    """Caught by the probe (dnpg run's in a subprocess, dnpg sim's in its own process) before anything starts: one
    line, exit 2, nothing in the run directory, no process (the probe itself for every case, the CLI for some)."""
    with pytest.raises(UserError) as e:
        probe(PettingZooConfig(kind="pettingzoo", factory=factory, kwargs=kwargs))
    assert needle in str(e.value) and "\n" not in str(e.value)
    f = scenario_file(tmp_path, factory=factory, kwargs=kwargs)
    for cmd in cmds:
        out = tmp_path / cmd
        p = dnpg(cmd, str(f), "--out", str(out), "--quiet", check=False, timeout=120)
        one_line_exit_2(p, needle)
        assert not (out / "metrics.jsonl").exists() and not (out / "processes.json").exists()


def test_bad_state_key_and_kind(tmp_path):
    p = dnpg("sim", str(scenario_file(tmp_path, kwargs={"no_state": True}, state="state")), "--out",
             str(tmp_path / "x"), "--quiet", check=False, timeout=120)
    one_line_exit_2(p, 'state = "state", but the env has no state()')
    bad = tmp_path / "bad.toml"
    bad.write_text('[env]\nkind = "gym"\nfactory = "a:b"\n')
    one_line_exit_2(dnpg("sim", str(bad), "--out", str(tmp_path / "y"), check=False, timeout=60),
                    'env: kind must be "path" or "pettingzoo"')
    bad.write_text('[env]\nkind = "pettingzoo"\nfactory = "mpe2"\n')
    one_line_exit_2(dnpg("sim", str(bad), "--out", str(tmp_path / "y"), check=False, timeout=60),
                    'expected "module:callable"')


def test_nan_mid_run_stops_sim_cleanly_with_the_finished_rounds_kept(tmp_path):
    """A NaN in the env's state after the probe (reset 40 of lane 0's instance): dnpg sim stops with one line, the
    rounds before it stay in metrics.jsonl."""
    f = scenario_file(tmp_path, kwargs={"n": 2, "length": 3, "horizon": 6, "nan_after": 40},
                      extra="", name="nan")
    text = f.read_text().replace("rounds = 4", "rounds = 400")
    f.write_text(text)
    p = dnpg("sim", str(f), "--out", str(tmp_path / "run"), "--quiet", check=False, timeout=300)
    one_line_exit_2(p, "the env failed: round ")
    assert "the env's state holds NaN or inf" in p.stderr
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert 2 <= len(rows) < 400 and [r["round"] for r in rows] == list(range(len(rows)))


def test_agent_core_checks_vector_batches():
    """An agent's range check on a vector env's Batch: actions below the agent's action count and allowed by the
    mask; masks only for actions the agent has; states finite and of the spec's size."""
    from agent.core import AgentCore
    from dnpg.wire import protocol as pr
    cfg = {"kind": "pettingzoo", "factory": CORRIDOR, "kwargs": {"n": 2},
           "spec": probe(PettingZooConfig(kind="pettingzoo", factory=CORRIDOR, kwargs={"n": 2}))}
    p = Problem(scenario_from_dict({"env": cfg, "critic": {"T_c": 3}, "actor": {"batch": 2}}, "toy"))
    T, run = pr.Tensor.of, "t-run"
    core = AgentCore(p, 1, run)
    core.handle(pr.RoundStart(run=run, sender="coord", round=0, live=[1, 2]), 0.0)
    ok = dict(s=np.zeros((3, 3)), a=np.zeros((3, 2), dtype=np.int64), s2=np.zeros((3, 3)),
              a2=np.zeros((3, 2), dtype=np.int64), done=np.array([0, 1, 0]), bs=np.zeros((2, 3)),
              ba=np.array([[2, 0], [1, 1]]), bm=np.ones((2, 2, 3), dtype=np.int64))

    def verdict(**change):
        msg = pr.Batch(run=run, sender="env", round=0, **{k: T(np.asarray(v)) for k, v in {**ok, **change}.items()})
        return core.check_batch(msg)

    assert verdict() is None
    assert verdict(a=np.full((3, 2), 3)) == "range"  # an action the agent does not have
    bm = ok["bm"].copy()
    bm[1, 0, 1] = 0
    assert verdict(bm=bm) == "range"  # agent 1's action 1 in state 1 is masked
    assert verdict(bm=np.zeros((2, 2, 3), dtype=np.int64)) == "range"  # no action at all
    assert verdict(done=np.array([0, 2, 0])) == "range"
    assert verdict(s=np.zeros((3, 4))) == "shape"
    assert verdict(bs=np.zeros((2, 3), dtype=np.int64)) == "shape"
    r = pr.Reward(run=run, sender="env", round=0, agent=1, r=T(np.array([-3.0, -1e6, 2.0])))
    assert core.check_reward(r) is None  # any finite reward (a path network's have a range)
    bad = pr.Reward.model_construct(run=run, sender="env", round=0, agent=1, r=pr.Tensor.model_construct(
        dtype="<f8", shape=[3], data=np.array([0.0, np.nan, 0.0]).tobytes()), kind="reward", v=1, step=0, seq=0)
    assert core.check_reward(bad) == "nonfinite"


def test_an_episodes_last_transition_has_no_bootstrap_term():
    """CriticStep.step(gamma_next=0): delta = Q(z) - (1-gamma) r (the TD target of an episode's last transition);
    the default is gamma (the paper's eq. 28a)."""
    from agent.steps import CriticStep
    from dnpg.model import networks as nw
    init = nw.shared_init(2, 4, 6, 0.6, 50.0, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    xx = rng.normal(size=(2, 2, 6))
    xx /= np.sqrt((xx * xx).sum(-1, keepdims=True))
    x, x2 = np.ascontiguousarray(xx[0]), np.ascontiguousarray(xx[1])
    q = float(ref.critic_q(init.W0, torch.from_numpy(x), init))
    q2 = float(ref.critic_q(init.W0, torch.from_numpy(x2), init))
    size = init.W0_flat.size
    step = lambda gn: CriticStep(init).step(np.empty(size), np.zeros(size), init.W0_flat, [], np.ones(1), 0, x, x2,  # noqa: E731
                                           -1.0, 0.1, 0.9, gn, 0.0)
    d_end, d = step(0.0), step(0.9)
    assert d_end == pytest.approx(q + 0.1, abs=1e-15) and d == pytest.approx(q + 0.1 - 0.9 * q2, abs=1e-15)
