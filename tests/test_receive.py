"""The agent's two doors for a W_j(t) (agent.receive): the raw frame the current step waits for (``on_W_frame``) and
the decoded message (``on_W``). Fed the same payloads, hostile ones included, a core behind the shell's delivery
(``machine.received`` with the frame door) and one that decodes everything end in the same state: the same
W_i(t) bits, the same instructions, the same counters; the frame door takes every frame it can and nothing else."""
from __future__ import annotations

import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from agent.core import AgentCore
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.machine import Publish, received
from tests.numerics_common import path_batch

RUN = "t-receive"
T_C = 6


def ring_scenario(tmp: Path) -> str:
    """A ring of 4 robots on the 3-2-1 network: two neighbours per step (the inbox holds one while the other
    comes), one phase."""
    text = """[env]
nodes = ["b1", "b2", "b3", "c1", "c2", "d"]
edges = [["b1", "c1"], ["b2", "c1"], ["b2", "c2"], ["b3", "c2"], ["c1", "d"], ["c2", "d"]]
destination = "d"
starts = ["b1", "b2", "b3", "b1"]
[topology]
kind = "ring"
"""
    path = tmp / "ring-4.toml"
    path.write_text(text)
    return str(path)


class Door:
    """A core behind a shell: ``fast`` delivers as dnpg.net.node does (the frame door first), else decode + check."""

    def __init__(self, problem: Problem, i: int, fast: bool):
        self.core = AgentCore(problem, i, RUN)
        self.keys, self.cap, self.fast, self.taken = routes.Keys(RUN), pr.message_cap(problem), fast, 0

    def handle(self, msg) -> list:
        return self.core.handle(msg, 0.0)

    def deliver(self, key: str, payload: bytes) -> list:
        got = received(self.core, self.keys, key, payload, self.cap, 0.0, self.core.on_W_frame if self.fast else None)
        if type(got) is list:
            self.taken += 1
            return got
        return self.core.handle(got, 0.0)


class NodeDoor:
    """The core behind a real ``dnpg.net.node.Node`` without a session (``Node.detached``): each payload goes in
    through ``Node._on_sample``, as a Zenoh thread delivers it (the door call and the lone W_i(t) put of its hot path);
    what the node puts is recorded."""

    def __init__(self, problem: Problem, i: int):
        from dnpg.net.node import Node
        self.core, self.puts = AgentCore(problem, i, RUN), []
        self.node = Node.detached(self.core, RUN, lambda key, payload: self.puts.append((key, bytes(payload))),
                                  max_bytes=pr.message_cap(problem), resend=True, w_keep=3)

    def handle(self, msg) -> list:
        out = self.core.handle(msg, 0.0)
        self.node._run(out)
        return out

    def deliver(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        """What the node put for this payload: (key, bytes)."""
        self.puts.clear()
        self.node._on_sample(SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload)))
        return list(self.puts)


def summary(out: list) -> list:
    """What the instructions say, comparable across cores (a W frame's bytes, any other message's fields)."""
    got = []
    for ins in out:
        if type(ins) is Publish and type(ins.msg) is pr.WMsg:
            got.append((ins.key, bytes(pr.encode(ins.msg))))
        elif type(ins) is Publish:
            got.append((ins.key, ins.msg.kind, ins.msg.round))
        else:
            got.append(repr(ins))
    return got


def state(core: AgentCore) -> tuple:
    return (core.W.tobytes(), core.theta.tobytes(), core.r.k, core.r.t, dict(core.stats), dict(core.rejected),
            {k: sorted(v) for k, v in core.inbox.items()})


def start_round(doors, problem, k: int) -> dict[int, list]:
    """Round k's RoundStart, Batch and Reward to every door: what each publishes (W_i(0) among it)."""
    n = problem.n
    s = np.repeat(problem.world.start[None], T_C, 0)
    out = {}
    for d in doors:
        o = d.handle(pr.RoundStart(run=RUN, sender="coord", round=k, live=list(range(1, n + 1))))
        o += d.handle(path_batch(RUN, problem.world, s, np.zeros_like(s), round=k))
        o += d.handle(pr.Reward(run=RUN, sender="env", round=k, agent=d.core.i, r=pr.Tensor.of(np.full(T_C, -0.1 * d.core.i))))
        out[id(d)] = o
    return out


def W_frames(out: list) -> list[tuple[str, bytes]]:
    return [(o.key, bytes(pr.encode(o.msg))) for o in out if type(o) is Publish and type(o.msg) is pr.WMsg]


def hostile_variants(frame: bytes, W_bytes: int) -> dict[str, bytes]:
    """The frame, broken one way at a time."""
    start = len(frame) - W_bytes
    out = {}
    b = bytearray(frame)
    b[2] = 9  # version
    out["version"] = bytes(b)
    b = bytearray(frame)
    struct.pack_into("<q", b, 24, -1)  # seq
    out["negative seq"] = bytes(b)
    b = bytearray(frame)
    struct.pack_into("<q", b, 16, -1)  # step
    out["negative step"] = bytes(b)
    b = bytearray(frame)
    b[start - 1] = 1  # the padding
    out["padding"] = bytes(b)
    b = bytearray(frame)
    b[start:start + 8] = struct.pack("<d", float("nan"))
    out["nan"] = bytes(b)
    b = bytearray(frame)
    b[start:start + 8] = struct.pack("<d", 1e6)
    out["out of range"] = bytes(b)
    out["truncated"] = frame[:-8]
    out["one byte more"] = frame + b"\0"
    return out


@pytest.mark.parametrize("which", ["path-3-2-1", "ring-4"])
def test_both_doors_give_the_same_bits_and_counts(which, tmp_path):
    scen = "scenarios/path-3-2-1.toml" if which == "path-3-2-1" else ring_scenario(tmp_path)
    problem = Problem(load_scenario(scen, [f"critic.T_c={T_C}", f"actor.batch={T_C}"]))
    keys, i = routes.Keys(RUN), 2
    peers = [Door(problem, j, fast=True) for j in range(1, problem.n + 1) if j != i]  # they make the real frames
    doors = [Door(problem, i, fast=True), Door(problem, i, fast=False)]
    node, node_W = NodeDoor(problem, i), []
    W_bytes = problem.init.W0_np.size * 8
    rng = np.random.default_rng(0)
    stale = None
    for k in range(2):
        started = start_round(peers + doors + [node], problem, k)
        sent = {p.core.i: W_frames(started[id(p)]) for p in peers}  # W_j(0)
        own = W_frames(started[id(doors[0])])
        assert own == W_frames(started[id(doors[1])])
        for t in range(T_C):
            deliveries = []
            for j in rng.permutation(sorted(sent)):
                for key, frame in sent[int(j)]:
                    deliveries += [(key, bad) for bad in hostile_variants(frame, W_bytes).values()]
                    other = (keys.W(int(j), 1 - (k * T_C + t) % 2) if problem.schedule.period == 2 else "x/y")
                    deliveries += [(key, frame), (key, frame), (other, frame)]  # it, a duplicate, on another key
            if stale is not None:
                deliveries.append(stale)
            published = []
            for key, payload in deliveries:
                got = [d.deliver(key, payload) for d in doors]
                assert summary(got[0]) == summary(got[1]), (k, t, key)
                assert state(doors[0].core) == state(doors[1].core), (k, t)
                put = node.deliver(key, payload)  # the shell carries out what the door says (a report's timing aside)
                assert [p for p in put if p[1][:2] == pr.W_MAGIC] == W_frames(got[0]), (k, t, key)
                assert [p[0] for p in put] == [o.key for o in got[0] if type(o) is Publish], (k, t, key)
                assert state(node.core) == state(doors[0].core), (k, t)
                node_W += [p[1] for p in put if p[1][:2] == pr.W_MAGIC]
                published += W_frames(got[0])
            stale = deliveries[-1]
            # the peers mix step t (every W_j(t), the door's own W_i(t) included) and publish their W_j(t+1)
            everything = [f for fs in sent.values() for f in fs] + own
            sent = {p.core.i: W_frames([o for key, frame in everything for o in p.deliver(key, frame)]) for p in peers}
            own = published  # W_i(t+1)
            assert (t + 1 == T_C) == (not own)
        assert doors[0].core.done_round == k and doors[1].core.done_round == k
    per_step = len(doors[0].core.phase_nbrs[0])
    assert doors[0].taken == 2 * T_C * per_step and doors[1].taken == 0
    rej = doors[0].core.rejected
    assert rej.get("nonfinite", 0) > 0 and rej.get("range", 0) > 0 and rej.get("schema", 0) > 0, rej
    assert doors[0].core.stats == doors[1].core.stats == node.core.stats
    assert [bytes(e[2]) for e in node.node.sent_W] == node_W[-3:]  # what a Resend would put again


def test_the_frame_door_takes_only_the_awaited_step(tmp_path):
    """Early (the next step's, the next round's) and resent frames go to the decoding door; the awaited one does not."""
    problem = Problem(load_scenario(ring_scenario(tmp_path), [f"critic.T_c={T_C}", f"actor.batch={T_C}"]))
    d = Door(problem, 1, fast=True)
    start_round([d], problem, 0)
    W0 = problem.init.W0_np
    frame = lambda j, k, t: pr.encode(pr.w_message(RUN, f"agent/{j}", k, t, 1, W0.tobytes(), list(W0.shape)))  # noqa: E731
    key = routes.Keys(RUN).W
    assert d.core.on_W_frame(key(2, 0), frame(2, 0, 1), 0.0) is None  # the next step
    assert d.core.on_W_frame(key(2, 0), frame(2, 1, 0), 0.0) is None  # the next round
    assert d.core.on_W_frame(key(3, 0), frame(3, 0, 0), 0.0) is None  # not a neighbour of 1 in a ring of 4
    assert d.core.on_W_frame(key(2, 0), frame(4, 0, 0), 0.0) is None  # another sender on 2's key
    assert d.core.on_W_frame(key(2, 0), frame(2, 0, 0), 0.0) == []  # awaited: in, the step still waits for 4
    assert d.core.on_W_frame(key(2, 0), frame(2, 0, 0), 0.0) is None  # its duplicate
    out = d.core.on_W_frame(key(4, 0), frame(4, 0, 0), 0.0)  # the step's last W: mixed, W_1(1) published
    assert [o.msg.step for o in out if type(o) is Publish] == [1] and d.core.r.t == 1
    assert d.core.stats["W_received"] == 2 and d.core.rejected == {}
