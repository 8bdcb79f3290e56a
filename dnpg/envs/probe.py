"""The env spec: what every process needs of a PettingZoo env, found by probing it once, carried as data.

``resolve(scenario)`` returns the scenario with ``[env.spec]`` filled in: the agents (``possible_agents`` order),
their action counts, the state's size, whether the env gives action masks, the per-coordinate centre and spread of the
state (the feature scaling of ``vector-centered``) and the largest |reward| seen (the reward scale). The probe plays
``EPISODES`` episodes (at most ``MAX_STEPS`` steps in all) with every agent uniform over its allowed actions, from
the stream ``stream(0, "env", "probe")``: deterministic, and the same for every seed of a scenario. The spec goes into
the run's config.toml, which every process reads: agents build their features from it without importing the env,
and the envserver checks its live env against it.

``dnpg sim`` probes in its own process; ``dnpg run`` and ``dnpg prepare`` in a short subprocess
(``python -m dnpg.envs.probe``, the env's config as JSON on stdin, the spec as JSON on stdout), so that the template
``dnpg run`` forks its children from never imports the env's package.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from dnpg.errors import UserError
from dnpg.model.config import EnvSpec, PettingZooConfig, Scenario, scenario_from_dict
from dnpg.model.env import EnvError
from dnpg.model.rng import stream

EPISODES = 20
MAX_STEPS = 4000


def probe(cfg: PettingZooConfig) -> dict:
    """The spec of the env ``cfg`` names (a dict of EnvSpec's fields); bad input is a UserError."""
    from dnpg.envs.pettingzoo import PettingZooEnv
    env = PettingZooEnv(cfg.factory, cfg.kwargs, cfg.gamma, cfg.state, max_lanes=1)
    rng, lane = stream(0, "env", "probe"), np.zeros(1, dtype=np.int64)
    states, r_max, steps, episodes = [], 0.0, 0, 0
    try:
        while episodes < EPISODES and steps < MAX_STEPS:
            env.reset(lane, rng)
            episodes += 1
            states.append(env.states(lane)[0])
            while steps < MAX_STEPS:
                m = env.masks(lane)
                p = (m / m.sum(-1, keepdims=True)).cumsum(-1)
                a = np.minimum((rng.random(m.shape[:2])[..., None] >= p).sum(-1), m.shape[-1] - 1)
                a = np.where(np.take_along_axis(m, a[..., None], -1)[..., 0], a, np.argmax(m, -1))
                out = env.step(lane, a)
                steps += 1
                r_max = max(r_max, float(np.abs(out.rewards).max()))
                if out.ended[0]:
                    break
                states.append(env.states(lane)[0])
    except EnvError as e:
        raise UserError(f"env: {e}") from None
    S = np.stack(states)
    center, scale = S.mean(0), S.std(0)
    scale = np.where(scale > 1e-9 * np.maximum(1.0, np.abs(center)), scale, 1.0)  # a constant coordinate: unscaled
    spec = EnvSpec(agents=env.agents, n_actions=env.n_actions.tolist(), state_dim=env.state_dim, masks=env.has_masks,
                   center=center.tolist(), scale=scale.tolist(), reward_scale=r_max if r_max > 0 else 1.0,
                   probe={"episodes": episodes, "steps": steps, "seed": 0})
    return spec.model_dump(mode="json")


def probe_in_subprocess(cfg: PettingZooConfig, timeout: float = 600.0) -> dict:
    """``probe`` in a child process (``python -m dnpg.envs.probe``): this process never imports the env."""
    p = subprocess.run([sys.executable, "-m", "dnpg.envs.probe"], input=cfg.model_dump_json(exclude={"spec"}),
                       capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
        raise UserError((lines[-1].removeprefix("error: ") if lines else f"env probe exited {p.returncode}"))
    return json.loads(p.stdout)


def resolve(scenario: Scenario, in_process: bool = False) -> Scenario:
    """The scenario with its env's spec (a path network, or a spec already there: unchanged)."""
    env = scenario.env
    if env.kind != "pettingzoo" or env.spec is not None:
        return scenario
    spec = probe(env) if in_process else probe_in_subprocess(env)
    data = scenario.model_dump(mode="json", exclude_none=True)
    data["env"]["spec"] = spec
    return scenario_from_dict(data, scenario.name)


def main() -> int:
    try:
        cfg = PettingZooConfig.model_validate_json(sys.stdin.read())
        print(json.dumps(probe(cfg)))
        return 0
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the user's env raised something odd: one line, never a traceback
        print(f"error: env: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
