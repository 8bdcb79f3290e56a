"""The paper's world as a PettingZoo ParallelEnv (dnpg.envs.export): PettingZoo's own API test, and through the
adapter it is the native world: the same transitions, and a Monte Carlo J within its interval of the exact J."""
from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from dnpg.envs import make_env
from dnpg.envs.export import parallel_env
from dnpg.envs.path import PathEnv
from dnpg.envs.probe import resolve
from dnpg.model.config import scenario_from_dict
from dnpg.model.exact import ExactEvaluator
from dnpg.model.problem import Problem
from dnpg.model.rng import stream
from envserver.sampler import PolicySampler, monte_carlo_J
from tests.conftest import SCENARIOS

SC321 = str(SCENARIOS / "path-3-2-1.toml")


@pytest.mark.parametrize("max_steps", [None, 4])
def test_exported_world_passes_the_parallel_api_test(max_steps):
    parallel_api_test(parallel_env(scenario=SC321, max_steps=max_steps), num_cycles=1000)


def adapted(scenario: str = SC321) -> Problem:
    """The exported world behind the PettingZoo adapter, as a user's scenario file names it."""
    env = {"kind": "pettingzoo", "factory": "dnpg.envs.export:parallel_env", "kwargs": {"scenario": scenario}}
    return Problem(resolve(scenario_from_dict({"env": env}, "adapted"), in_process=True))


def test_adapted_world_makes_the_native_transitions(problem):
    """Joint actions drawn uniformly from the masks: the adapter's states (node indices), masks and rewards equal the
    native world's step by step; a robot at the destination is absorbing (reward 0, action 0 only), and the adapted
    episode ends when every robot is there (the native world's settled state)."""
    nat = problem("path-3-2-1").world
    ad = adapted()
    assert ad.world.agents == tuple(f"robot_{i}" for i in range(1, 7)) and ad.world.state_dim == 6
    env, native = make_env(ad), PathEnv(nat)
    lane, rng = np.array([0]), np.random.default_rng(0)
    ended = 0
    for episode in range(30):
        env.reset(lane, stream(episode, "t"))
        native.reset(lane, stream(episode, "t"))
        while True:
            s, m = env.states(lane), env.masks(lane)
            assert np.array_equal(s, native.states(lane)) and np.array_equal(m, native.masks(lane))
            a = np.array([[rng.choice(np.flatnonzero(m[0, j])) for j in range(6)]])
            out, want = env.step(lane, a), native.step(lane, a)
            assert np.array_equal(out.rewards, want.rewards)
            if out.ended[0]:
                assert native.settled(lane)[0] and env.settled(lane)[0]
                ended += 1
                break
            assert not native.settled(lane)[0]
    assert ended == 30


def test_adapted_monte_carlo_J_is_within_its_interval_of_the_exact_J(problem):
    """A policy of the native world (its features read the state vector: the node indices) evaluated exactly on the
    native world and by Monte Carlo on the adapted one: |J_mc - J| <= the 95% half-width."""
    nat = problem("path-3-2-1")
    rng = np.random.default_rng(3)
    thetas = nat.init.W0_np + 3.0 * rng.standard_normal(nat.init.W0_np.shape)
    J = ExactEvaluator(nat.world, nat.feature_name, nat.init).J(thetas)
    pol = PolicySampler(nat.world, nat.feature_name, nat.init, thetas)
    mc = monte_carlo_J(make_env(adapted()), pol, stream(0, "test", "adapted"), episodes=2000)
    assert 0 < mc.half_width < 0.002 and abs(mc.J - J) <= mc.half_width, (J, mc)
