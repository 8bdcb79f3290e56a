"""The per-step work a dnpg agent cannot skip, on the raw ring (``_ring_worker.py --scenario FILE``).

The raw ring averages bare vectors. This variant does, per step and neighbour, what every dnpg agent
must do with a W_j(t) whatever its protocol: check its frame as the agent does (agent.receive: its header's bytes
against the sender's, or dnpg's codec for anything else) and against its key (run, sender), measure its distance
from W(0) (the range check of S_B^W, also the finite check), and, once both neighbours are in, the critic step of
``agent.steps.CriticStep`` (the TD semi-gradient, the mix in row order, the bound or the projection, W_i,out's
accumulator) written into the frame W_i(t+1) travels in. It leaves out the agent's protocol state machine (rounds, inbox, deadlines, stats):
``bench/consensus.py`` reports dnpg against this floor and the floor against the raw ring, which
splits the gap between the stack (the kernels, the codec, validation) and dnpg's own glue.

The features are those of the scenario's start state (a fixed z = z'), the reward a constant of the
worker (-0.1 (i+1): the W_i differ, so the mix matters): the operations and shapes are the agent's.
"""
from __future__ import annotations

import hashlib
import struct

import numpy as np

from agent import steps
from dnpg.wire import protocol as pr
from dnpg.wire.wframe import WFrames, expected_frame, frame_matches
from dnpg.wire import routes
from dnpg.model.config import load_scenario
from dnpg.model.features import features
from dnpg.model.problem import Problem


PARTS = ("codec", "step")
_STEP = struct.Struct("<q")  # a W frame's step (bytes 16..24)
_HDR = struct.Struct("<qd")  # without the codec: step t, the sender's bound on its distance from W(0)


class FloorRing:
    """Worker i's (0-based) view: decodes and checks each W_j(t), keeps (W_j(t), its distance from W(0)) in the
    worker's per-step buffer ``ring`` (``_ring_worker.Ring``), and makes the critic step into the frame W_i(t+1)
    travels in (as the agent does).

    ``parts`` takes the floor apart: without "codec", W travels as a raw header (step, and the sender's own
    bound on its distance from W(0), which the critic step's projection bound needs) + bytes: no decode,
    check, or range check; without "step", W_i(t+1) is the plain average of the three W."""

    def __init__(self, scenario: str, i: int, n: int, run_id: str, ring, parts: tuple[str, ...] = PARTS):
        if not parts or set(parts) - set(PARTS):
            raise ValueError(f"parts {parts}: a non-empty subset of {PARTS}")
        self.codec, self.critic = "codec" in parts, "step" in parts
        self.ring = ring
        self.p = Problem(load_scenario(scenario))
        if self.p.n != n:
            raise ValueError(f"{scenario}: {self.p.n} agents, the ring has {n}")
        self.i = i
        self.keys, self.sender = routes.Keys(run_id), f"agent/{i + 1}"
        self.cap = pr.message_cap(self.p)
        init = self.p.init
        self.ws = steps.CriticStep(init)
        self.shape = list(init.W0_np.shape)
        self.frames = WFrames(run_id, self.sender, self.shape)
        self.frame = self.frames.take()
        self.frame.data[:] = init.W0_flat
        self.W = self.frame.data
        self.acc = np.zeros(self.W.size)  # W_i,out's numerator (eq. 29): the kernel accumulates it on the way
        world = self.p.world
        s = world.start[None]
        self.x = features(self.p.feature_name, world, s, np.zeros_like(s))[0]  # (N, d): z = z' = (s_0, stay)
        self.x_max = float(np.sqrt((self.x * self.x).sum(-1)).max()) * (1 + 1e-12)
        self.eta, self.gamma, self.r = self.p.scenario.critic.eta_c, self.p.scenario.env.gamma, -0.1 * (i + 1)
        ids = sorted({ring.left, i, ring.right})  # the row: agent ids 0-based, sorted
        self.others = [j for j in ids if j != i]
        self.own_pos = ids.index(i)
        self.weights = np.full(len(ids), 1.0 / 3.0)
        self.rejected = 0
        self.expected = {j: expected_frame(run_id, f"agent/{j + 1}", self.shape) for j in self.others}

    def key(self, j: int) -> str:
        return self.keys.W(j + 1, 0)  # a ring: one phase

    def message(self, t: int) -> bytes:
        """W_i(t), encoded as the agent encodes it (its frame: W_i(t) was written into it)."""
        if not self.codec:
            return _HDR.pack(t, self.ws.dist) + self.W.tobytes()
        return pr.encode(self.frames.message(self.frame, 0, t, t + 1))

    def on_sample(self, j: int, key: str, data: bytes) -> None:  # Zenoh thread
        if not self.codec:
            step, dist = _HDR.unpack_from(data)
            return self.ring.keep(step, j, (np.frombuffer(data, "<f8", offset=_HDR.size), dist))
        e = self.expected[j]  # the agent's shortcut (agent.receive): a frame with the bytes of j's frames
        if frame_matches(data, e):
            step = _STEP.unpack_from(data, 16)[0]
            w = np.frombuffer(data, "<f8", self.ws.size, e[2])
            got = (w, self.ws.distance(w))
        else:  # anything else: decoded and checked
            try:
                msg = pr.decode(data, self.cap, finite_W=False)  # the range check is the finite one
                routes.check(self.keys, key, msg)
            except pr.ProtocolError:
                self.rejected += 1
                return
            step, got = msg.step, self.ws.receive(msg.W.data)
        if not got[1] <= self.p.init.radius * (1 + 1e-9):
            self.rejected += 1
            return
        self.ring.keep(step, j, got)

    def step(self, got: dict[int, tuple[np.ndarray, float]]) -> None:
        """W_i(t+1) by the agent's critic step, with the neighbours' W_j(t) in row order."""
        nbrs = [got[j][0] for j in self.others]
        frame = self.frames.take(busy=self.frame)
        if not self.critic:
            frame.data[:] = (sum(nbrs, self.W) / (len(nbrs) + 1))
        else:
            far = max(v[1] for v in got.values())
            self.ws.step(frame.data, self.acc, self.W, nbrs, self.weights, self.own_pos, self.x, self.x, self.r,
                         self.eta, self.gamma, self.gamma, far, self.x_max)
        self.frame, self.W = frame, frame.data

    def digest(self) -> str:
        return hashlib.sha256(self.W.tobytes()).hexdigest()
