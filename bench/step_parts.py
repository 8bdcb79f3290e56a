"""What one agent-step costs, part by part, in one process: the isolated cost of each piece of the hot path.

    python bench/step_parts.py [--scenario scenarios/path-3-2-1.toml] [--ring N] [--repeat 2000]
    python bench/step_parts.py --ring N --vs-floor [--rounds 7]
    python bench/step_parts.py --kernels-split [--rounds 5]

For the agent core of a real problem (the shipped 3-2-1, or with ``--ring N`` the ring-N scenario of
bench/consensus.py): the critic step (agent.steps.CriticStep), encoding a W message, decoding + checking one
(protocol.decode, routes.check), the range check (ball_distance), and the whole agent-step as the core runs it
(``AgentCore.handle`` of every neighbour's W_j(t) of a step, through the critic step, to the W_i(t+1) it
publishes, instructions included), with the neighbours' messages pre-encoded and decoded as the shell does; and
the same through a session-less ``dnpg.net.node.Node`` (``agent_step_in_node``: the shell's lock, the door call,
the put of W_i(t+1) and its resend buffer, as a Zenoh thread runs it). ``--vs-floor`` reports both against the
floor ring's step.
Median microseconds per call over ``--repeat`` calls. Prints JSON. ``--against TREE`` runs the same bench of another
checkout (the code before a change) in turn with this one, in one run: the figures side by side and their ratio.
The live system's per-step time comes from bench/consensus.py and bench/profile_agent.py; the difference is what
running it in processes adds.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _host import host  # noqa: E402
from agent.core import AgentCore  # noqa: E402
from dnpg.model.config import load_scenario  # noqa: E402
from dnpg.model.networks import ball_distance  # noqa: E402
from dnpg.model.problem import Problem  # noqa: E402
from dnpg.wire import protocol as pr  # noqa: E402
from dnpg.wire import routes  # noqa: E402
from dnpg.wire.machine import received  # noqa: E402

RUN = "parts"


def timed(fn, repeat: int) -> float:
    """Median microseconds of ``fn()`` (batches of 10 calls, to keep the clock's own cost out)."""
    out = []
    for _ in range(max(repeat // 10, 5)):
        t0 = time.perf_counter()
        for _ in range(10):
            fn()
        out.append((time.perf_counter() - t0) / 10 * 1e6)
    return statistics.median(out)


def _round_start(problem: Problem, i: int) -> list:
    """Round 0's RoundStart, Batch and agent i's Reward (every state the start state): the critic then waits for
    its neighbours' W_j(0)."""
    T_c, n, T = problem.scenario.critic.T_c, problem.n, pr.Tensor.of
    z = np.repeat(problem.world.start[None], T_c, 0)
    zb = np.repeat(problem.world.start[None], problem.scenario.actor.batch, 0)
    return [pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, n + 1))),
            pr.Batch(run=RUN, sender="env", round=0, s=T(z * 1.0), a=T(np.zeros_like(z)), s2=T(z * 1.0),
                     a2=T(np.zeros_like(z)), done=T(np.zeros(T_c, dtype=np.int64)), bs=T(zb * 1.0),
                     ba=T(np.zeros_like(zb)), bm=T(problem.world.valid(zb).astype(np.int64))),
            pr.Reward(run=RUN, sender="env", round=0, agent=i, r=T(np.full(T_c, -0.5)))]


def _W_payloads(problem: Problem, core: AgentCore, keys: routes.Keys, t: int) -> list[tuple[str, bytes]]:
    """(key, frame) of every neighbour's fresh W_j(t) that agent-step t of ``core`` waits for."""
    W, shape, phase = problem.init.W0_np.tobytes(), list(problem.init.W0_np.shape), t % core.period
    return [(keys.W(j, phase), pr.encode(pr.w_message(RUN, f"agent/{j}", 0, t, t + 1, W, shape)))
            for j in sorted(core.phase_nbrs[phase])]


def core_steps(problem: Problem, i: int, repeat: int) -> float:
    """Median us per agent-step of AgentCore.handle: each step, the W_j(t) of every neighbour of step t (decoded
    from real payloads, as the shell hands them over) -> the critic step -> the W_i(t+1) to publish."""
    return statistics.median(core_round(problem, i)[1])


def core_round(problem: Problem, i: int) -> tuple[AgentCore, list[float]]:
    """Agent i's core after round 0's T_c - 1 steps as ``core_steps`` times them, and us per step."""
    core, keys, cap = AgentCore(problem, i, RUN), routes.Keys(RUN), pr.message_cap(problem)
    for msg in _round_start(problem, i):
        core.handle(msg, 0.0)
    per_step = []
    for t in range(problem.scenario.critic.T_c - 1):
        payloads = _W_payloads(problem, core, keys, t)
        t0 = time.perf_counter()
        for key, p in payloads:  # as the shell delivers it (dnpg.net.node.Node._deliver)
            out = received(core, keys, key, p, cap, 0.0, core.on_W_frame)
            if type(out) is not list:
                out = core.handle(out, 0.0)
        for o in out:  # the shell encodes what it publishes
            pr.encode(o.msg)
        per_step.append((time.perf_counter() - t0) * 1e6)
    return core, per_step


def node_steps(problem: Problem, i: int) -> float:
    """Median us per agent-step as a live agent makes it: ``core_steps``'s payloads through a session-less
    ``dnpg.net.node.Node`` (``Node._on_sample``: the lock, the core's door, the put of W_i(t+1) with its resend
    buffer), the put itself a no-op."""
    from types import SimpleNamespace

    from dnpg.net.node import Node
    T_c = problem.scenario.critic.T_c
    core = AgentCore(problem, i, RUN)
    node = Node.detached(core, RUN, lambda key, payload: None, max_bytes=pr.message_cap(problem), resend=True)
    for msg in _round_start(problem, i):
        node._run(core.handle(msg, node.now()))
    per_step = []
    for t in range(T_c - 1):
        samples = [SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda p=p: p))
                   for key, p in _W_payloads(problem, core, node.keys, t)]
        t0 = time.perf_counter()
        for s in samples:
            node._on_sample(s)
        per_step.append((time.perf_counter() - t0) * 1e6)
    if core.r.t != T_c - 1:
        raise RuntimeError(f"the node made {core.r.t} of {T_c - 1} steps")
    return statistics.median(per_step)


def floor_steps(scenario: str, n: int) -> float:
    """Median us per step of the floor ring's worker 0 (bench/_ring_floor.py) as its receiving thread runs it, with the
    same fresh payloads as ``core_steps``: both W_j(t) checked and kept, the critic step, W_i(t+1) encoded."""
    from _ring_floor import FloorRing
    from _ring_worker import Ring
    ring = Ring(n - 1, 1)
    fl = FloorRing(scenario, 0, n, RUN, ring)
    W, per = fl.p.init.W0_np.tobytes(), []
    for t in range(fl.p.scenario.critic.T_c - 1):
        payloads = [(j, fl.key(j), pr.encode(pr.w_message(RUN, f"agent/{j + 1}", 0, t, t + 1, W, fl.shape)))
                    for j in fl.others]
        t0 = time.perf_counter()
        for j, key, p in payloads:
            fl.on_sample(j, key, p)
        fl.step(ring.ready(t))
        fl.message(t + 1)
        per.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(per)


def vs_floor(a) -> int:
    """dnpg's agent-step in its core against the floor ring's step, alternately in this process, --rounds times: the
    per-step glue the agent adds to the work no agent can skip, without Zenoh or the machine's load in the ratio."""
    with tempfile.TemporaryDirectory() as td:
        from consensus import scenario_for
        scen = str(scenario_for(a.ring, Path(td))[0])
        problem = Problem(load_scenario(scen, ["critic.T_c=200"]))
        floor, dnpg, node = [], [], []
        for _ in range(a.rounds):
            floor.append(floor_steps(scen, a.ring))
            dnpg.append(core_steps(problem, 1, 0))
            node.append(node_steps(problem, 1))
    ratios = [d / f for d, f in zip(dnpg, floor)]
    node_ratios = [d / f for d, f in zip(node, floor)]
    print(json.dumps({"scenario": f"ring-{a.ring}", "host": host(), "floor_us": floor, "dnpg_us": dnpg,
                      "dnpg_over_floor": ratios,
                      "median_dnpg_over_floor": statistics.median(ratios), "dnpg_node_us": node,
                      "node_over_floor": node_ratios, "median_node_over_floor": statistics.median(node_ratios)},
                     indent=2))
    return 0


def kernels_split(a) -> int:
    """``--kernels-split``: the agent-step (in the core and through the node) with its compiled kernels and with them
    stubbed out (the critic step and the range check return at once), alternately --rounds times in this process:
    what the kernels take of the step, and what the Python around them takes."""
    from agent import steps
    problem = Problem(load_scenario(a.scenario, ["critic.T_c=400"]))
    real = (steps._critic_step, steps._ball_distance)
    runs: dict[str, list[float]] = {"core": [], "node": [], "core_python": [], "node_python": []}
    try:
        for _ in range(a.rounds):
            steps._critic_step, steps._ball_distance = real
            runs["core"].append(core_steps(problem, 1, 0))
            runs["node"].append(node_steps(problem, 1))
            steps._critic_step = lambda *args: (0.01, 0.3, 0)  # (delta, the new distance bound, ...): what it returns
            steps._ball_distance = lambda w, W0, n: 0.3
            runs["core_python"].append(core_steps(problem, 1, 0))
            runs["node_python"].append(node_steps(problem, 1))
    finally:
        steps._critic_step, steps._ball_distance = real
    med = {k: statistics.median(v) for k, v in runs.items()}
    print(json.dumps({"scenario": a.scenario, "host": host(), "runs_us": runs, "median_us": med,
                      "kernels_us_in_core": med["core"] - med["core_python"]}, indent=2))
    return 0


def side_by_side(a) -> int:
    """This tree and every --against tree, each in its own process (PYTHONPATH = the tree), in turn, --rounds times."""
    trees = [ROOT] + [Path(t).resolve() for t in a.against]
    args = ["--repeat", str(a.repeat)] + (["--ring", str(a.ring)] if a.ring else
                                          ["--scenario", str((Path.cwd() / a.scenario).resolve())])
    runs: dict[str, list[dict]] = {str(t): [] for t in trees}
    for _ in range(a.rounds):
        for t in trees:
            env = {**os.environ, "PYTHONPATH": str(t)}
            out = subprocess.run([sys.executable, str(t / "bench" / "step_parts.py"), *args], cwd=t, env=env,
                                 capture_output=True, text=True, check=True).stdout
            runs[str(t)].append(json.loads(out))
    best = {t: {part: min(r["us"][part] for r in rs) for part in rs[0]["us"]} for t, rs in runs.items()}
    me = best[str(ROOT)]["agent_step_in_core"]
    print(json.dumps({"scenario": runs[str(ROOT)][0]["scenario"], "rounds": a.rounds, "host": host(), "us": best,
                      "agent_step_ratio": {t: me / b["agent_step_in_core"] for t, b in best.items() if t != str(ROOT)},
                      "runs": runs}, indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/path-3-2-1.toml")
    ap.add_argument("--ring", type=int, default=None, help="the ring-N scenario of bench/consensus.py instead")
    ap.add_argument("--repeat", type=int, default=2000)
    ap.add_argument("--against", action="append", default=[], metavar="TREE",
                    help="also the code in TREE (another checkout, its own bench/step_parts.py), interleaved with this "
                         "one --rounds times in one run: each tree's least disturbed (smallest) figure per part, and "
                         "this tree's over each TREE's")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--vs-floor", action="store_true", help="with --ring N: the agent-step against the floor ring's "
                    "step (bench/_ring_floor.py), alternately --rounds times in this process")
    ap.add_argument("--kernels-split", action="store_true", help="the agent-step with its kernels and with them "
                    "stubbed, alternately --rounds times: the kernels' share and the Python's")
    a = ap.parse_args()
    if a.kernels_split:
        return kernels_split(a)
    if a.vs_floor:
        if not a.ring:
            ap.error("--vs-floor needs --ring N")
        return vs_floor(a)
    if a.against:
        return side_by_side(a)
    with tempfile.TemporaryDirectory() as td:
        if a.ring:
            from consensus import scenario_for
            scen = str(scenario_for(a.ring, Path(td))[0])
        else:
            scen = a.scenario
        problem = Problem(load_scenario(scen, ["critic.T_c=200"]))
    init = problem.init
    n, (_, m, d) = problem.n, init.W0_np.shape
    from agent import steps
    ws = steps.CriticStep(init)
    rng = np.random.default_rng(0)
    size = n * m * d
    own = init.W0_flat + 0.01 * rng.standard_normal(size)
    slots = [ws.receive((init.W0_flat + 0.01 * rng.standard_normal(size)).tobytes())[0] for _ in range(2)]
    xx = rng.standard_normal((2, n, d))
    xx /= np.sqrt((xx * xx).sum(-1, keepdims=True))
    x, x2 = np.ascontiguousarray(xx[0]), np.ascontiguousarray(xx[1])
    weights = np.full(3, 1 / 3)
    out, acc = np.empty(size), np.zeros(size)
    bufs = [own, out]

    def critic():  # the ring's step (two neighbours), alternating its two buffers as the frames do
        ws.step(bufs[1], acc, bufs[0], slots, weights, 0, x, x2, -0.5, 1.0, 0.9, 0.9, 0.5, 1.0)
        bufs.reverse()

    keys = routes.Keys(RUN)
    Wb = init.W0_np.tobytes()
    msg = pr.w_message(RUN, "agent/2", 0, 3, 4, Wb, list(init.W0_np.shape))
    payload = pr.encode(msg)

    def decode_check():
        routes.check(keys, keys.W(2, 0), pr.decode(payload, finite_W=False))  # the agent's range check is the finite one

    res = {"scenario": scen if not a.ring else f"ring-{a.ring}", "W_shape": [n, m, d], "W_bytes": len(Wb),
           "host": host(),
           "us": {"critic_step": timed(critic, a.repeat),
                  "encode_W": timed(lambda: pr.encode(pr.w_message(RUN, "agent/1", 0, 3, 4, Wb, [n, m, d])), a.repeat),
                  "decode_check_W": timed(decode_check, a.repeat),
                  "ball_distance": timed(lambda: ball_distance(Wb, init), a.repeat),
                  "agent_step_in_core": core_steps(problem, 1, a.repeat),
                  "agent_step_in_node": node_steps(problem, 1)}}
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
