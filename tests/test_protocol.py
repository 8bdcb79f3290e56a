"""The wire protocol and the sans-IO cores, without any network."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
import torch

from agent.core import AgentCore
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.bus import key_matches
from dnpg.wire.machine import Checkpoint, Publish, Rejected
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.run.serial import run_serial
from tests.numerics_common import path_batch

RUN = "t-run"


def published(out) -> list[Publish]:
    return [o for o in out if type(o) is Publish]


def rejected(out) -> list[str]:
    return [o.reason for o in out if type(o) is Rejected]


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario("scenarios/path-1-1.toml", ["critic.T_c=3", "actor.batch=3"]))


def test_roundtrip_is_exact():
    """encode/decode keeps every float64 bit of a tensor and every header field."""
    W = torch.randn(6, 16, 14, dtype=torch.float64) * 1e-300
    m = pr.WMsg(run=RUN, sender="agent/3", round=7, step=2, seq=9, W=pr.Tensor.of(W))
    back = pr.decode(pr.encode(m))
    assert back == pr.w_message(RUN, "agent/3", 7, 2, 9, W.numpy().tobytes(), [6, 16, 14])
    assert torch.equal(torch.from_numpy(back.W.numpy()), W) and pr.encode(back) == pr.encode(m)


def test_W_frame_is_the_schema_fields_and_the_raw_data():
    """A W message travels as a frame: its header carries the WSchema fields, its data the float64 bytes in place (the
    decoded W is a view into the payload, no copy); a W as msgpack is refused."""
    W = np.arange(6.0).reshape(2, 3)
    rec = pr.w_message("run-x", "agent/3", 4, 5, 6, W.tobytes(), [2, 3])
    frame = pr.encode(rec)
    assert frame[:2] == pr.W_MAGIC and frame.endswith(W.tobytes()) and len(frame) % 8 == 0
    back = pr.decode(frame)
    assert back == rec and (back.run, back.sender, back.round, back.step, back.seq) == ("run-x", "agent/3", 4, 5, 6)
    assert back.W.data.obj is frame  # a view into the received bytes
    assert np.array_equal(np.frombuffer(back.W.data, "<f8").reshape(W.shape), W)  # a view of the frame: no copy
    model = pr.WSchema(run="run-x", sender="agent/3", round=4, step=5, seq=6,
                       W=pr.Tensor(dtype="<f8", shape=[2, 3], data=W.tobytes()))
    with pytest.raises(pr.ProtocolError, match="schema"):
        pr.decode(msgpack.packb(model.model_dump(), use_bin_type=True))


def _frame(**kw) -> bytes:
    """A W frame with any header field set by hand (for malformed ones)."""
    import struct
    f = {"magic": pr.W_MAGIC, "v": 1, "shape": [2], "run": b"r", "sender": b"agent/1", "round": 0, "step": 0, "seq": 0,
         "pad": None, "data": np.zeros(2).tobytes(), **kw}
    head = struct.pack("<2sBBHHqqq", f["magic"], f["v"], len(f["shape"]), len(f["run"]), len(f["sender"]), f["round"],
                       f["step"], f["seq"]) + struct.pack(f"<{len(f['shape'])}q", *f["shape"])
    n = len(head) + len(f["run"]) + len(f["sender"])
    return head + f["run"] + f["sender"] + (f["pad"] if f["pad"] is not None else bytes(-n % 8)) + f["data"]


@pytest.mark.parametrize("kw,reason", [
    ({}, None),
    ({"v": 2}, "version"),
    ({"shape": [1, 1, 1, 1, 2]}, "shape"),
    ({"shape": [3]}, "shape"),
    ({"data": np.zeros(2).tobytes() + b"x"}, "shape"),
    ({"pad": b"\x01" * 7}, "shape"),
    ({"round": -1}, "schema"),
    ({"seq": -5}, "schema"),
    ({"run": b"\xff\xfe"}, "schema"),
    ({"sender": b"a" * 65}, "schema"),
    ({"data": np.array([1.0, math.nan]).tobytes()}, "nonfinite"),
])
def test_malformed_W_frames_rejected_with_reason(kw, reason):
    frame = _frame(**kw)
    if reason is None:
        assert pr.decode(frame).W.shape == [2]
        return
    with pytest.raises(pr.ProtocolError) as e:
        pr.decode(frame)
    assert e.value.reason == reason
    with pytest.raises(pr.ProtocolError):
        pr.decode(frame[:20])  # truncated: never a crash


def test_a_range_checking_receiver_skips_the_finite_pass_and_rejects_what_it_skipped(problem):
    """decode(finite_W=False) lets a non-finite W frame through; the agent core, whose range check covers it, then
    rejects it as non-finite (and a finite W far off its ball as out of range)."""
    core = AgentCore(problem, 1, RUN)
    core.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, 7))), 0.0)
    W0 = problem.init.W0.numpy()
    for value, reason in ((math.inf, "nonfinite"), (math.nan, "nonfinite"), (1e200, "range")):
        bad = W0.copy()
        bad[1, 0, 0] = value
        frame = pr.encode(pr.w_message(RUN, "agent/2", 0, 0, 1, bad.tobytes(), list(W0.shape)))
        if value != 1e200:
            with pytest.raises(pr.ProtocolError, match="nonfinite"):
                pr.decode(frame)
        msg = pr.decode(frame, finite_W=False)
        assert rejected(core.handle(msg, 0.0)) == [reason]


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1", "msgpack"),
    (msgpack.packb([1, 2]), "schema"),
    (msgpack.packb({"v": 2, "kind": "W"}), "version"),
    (msgpack.packb({"v": 1, "kind": "nope", "run": RUN, "sender": "x", "round": 0}), "schema"),
    (msgpack.packb({"v": 1, "kind": "theta", "run": RUN, "sender": "agent/1", "round": 0,
                    "theta": {"dtype": "<f8", "shape": [2], "data": b"\0" * 8},
                    "W": {"dtype": "<f8", "shape": [0], "data": b""}}), "shape"),
    (msgpack.packb({"v": 1, "kind": "theta", "run": RUN, "sender": "agent/1", "round": 0,
                    "theta": {"dtype": "<f8", "shape": [1], "data": np.array([math.nan]).tobytes()},
                    "W": {"dtype": "<f8", "shape": [0], "data": b""}}), "nonfinite"),
    (msgpack.packb({"v": 1, "kind": "theta", "run": RUN, "sender": "agent/1", "round": -1,
                    "theta": {"dtype": "<f8", "shape": [0], "data": b""},
                    "W": {"dtype": "<f8", "shape": [0], "data": b""}}), "schema"),
])
def test_malformed_payloads_rejected_with_reason(payload, reason):
    """Every kind of malformed payload raises ProtocolError with its counter name."""
    with pytest.raises(pr.ProtocolError) as e:
        pr.decode(payload)
    assert e.value.reason == reason


def _wlog(**kw) -> bytes:
    d = {"v": 1, "kind": "wlog", "run": RUN, "sender": "agent/1", "round": 0, "shape": [1, 2], "rounds": [0],
         "steps": [0], "phases": [0], "seqs": [1], "wire_bytes": [64], "pub_ns": [1], "norms": [1.0],
         "digests": ["a" * 32]}
    return msgpack.packb({**d, **kw})


def test_wlog_checked_like_every_message():
    """An agent's log of its W stream: columns of one length, xxh3-128 hex digests, finite non-negative norms; only
    agent i on agent/i/wlog."""
    m = pr.decode(_wlog())
    assert type(m) is pr.WLog and m.digests == ["a" * 32]
    for kw in ({"steps": [0, 1]}, {"digests": ["A" * 32]}, {"digests": ["a" * 31]}, {"norms": [-1.0]},
               {"rounds": [-1]}, {"pub_ns": [1.5]}, {"shape": [1, 2, 3, 4, 5]}, {"rounds": [0] * (pr.WLOG_MAX + 1)}):
        with pytest.raises(pr.ProtocolError) as e:
            pr.decode(_wlog(**kw))
        assert e.value.reason == "schema", kw
    with pytest.raises(pr.ProtocolError) as e:
        pr.decode(_wlog(norms=[math.inf]))
    assert e.value.reason in ("nonfinite", "schema")
    keys = routes.Keys(RUN)
    routes.check(keys, keys.wlog(1), m)
    with pytest.raises(pr.ProtocolError, match="sender"):
        routes.check(keys, keys.wlog(2), m)


def test_sender_must_match_key():
    """A message is accepted only on the key its sender owns, and only for this run."""
    keys = routes.Keys(RUN)
    m = pr.WMsg(run=RUN, sender="agent/2", round=0, step=0, W=pr.Tensor.of(np.zeros(1)))
    routes.check(keys, keys.W(2, 0), m)
    routes.check(keys, keys.W(2, 1), m)  # the phase in the key is the receiver's business (core: "phase")
    for key in (keys.W(1, 0), keys.batch, keys.round, keys.W("02", 0), f"{keys.root}/agent/2/W"):
        with pytest.raises(pr.ProtocolError, match="sender"):
            routes.check(keys, key, m)
    with pytest.raises(pr.ProtocolError, match="run"):
        routes.check(routes.Keys("other"), routes.Keys("other").W(2, 0), m)
    r = pr.Reward(run=RUN, sender="env", round=0, agent=2, r=pr.Tensor.of(np.zeros(3)))
    with pytest.raises(pr.ProtocolError):
        routes.check(keys, keys.reward(1), r)  # agent 2's reward on agent 1's key
    with pytest.raises(pr.ProtocolError, match="kind"):
        routes.check(keys, keys.theta(2), m)  # agent 2's key, but the theta key carries theta messages only


def test_key_expressions():
    """The in-memory bus matches key expressions like Zenoh (* one chunk, ** any)."""
    assert key_matches("a/*/c", "a/b/c") and not key_matches("a/*/c", "a/b/b/c")
    assert key_matches("a/**", "a/b/c") and key_matches("a/**/c", "a/c") and not key_matches("a/*", "a/b/c")


def test_agent_core_emits_exact_messages(problem):
    """Agent 1's core: RoundStart -> theta; batch+reward -> W(0) to its step-0 partner; W_2(t) -> W(t+1)...
    -> report after T_c steps, with no message to anyone at a step where it has no neighbour."""
    core = AgentCore(problem, 1, RUN)
    out = core.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, 7))), 0.0)
    assert [(o.key, type(o.msg).__name__) for o in out] == [(core.keys.theta(1), "Theta")]
    z = np.zeros((3, 6), dtype=np.int64)
    batch = path_batch(RUN, problem.world, z, z)
    assert core.handle(batch, 0.1) == []
    out = core.handle(pr.Reward(run=RUN, sender="env", round=0, agent=1, r=pr.Tensor.of(-0.5 * np.ones(3))), 0.2)
    assert [(o.key, o.msg.step) for o in out] == [(core.keys.W(1, 0), 0)]  # step 0: matching {1-2}, phase 0
    assert core.waiting_for() == {2}
    W2 = pr.Tensor.of(problem.init.W0)
    out = core.handle(pr.WMsg(run=RUN, sender="agent/2", round=0, step=0, W=W2), 0.3)
    assert [(o.key, o.msg.step) for o in out] == [(core.keys.W(1, 1), 1)]  # step 1: matching {6-1}, phase 1
    assert core.waiting_for() == {6}
    out = core.handle(pr.WMsg(run=RUN, sender="agent/6", round=0, step=1, W=W2), 0.4)
    assert [(o.key, o.msg.step) for o in out] == [(core.keys.W(1, 0), 2)]
    out = core.handle(pr.WMsg(run=RUN, sender="agent/2", round=0, step=2, W=W2), 0.6)
    assert [type(o) for o in out] == [Checkpoint, Publish]  # checkpoint the round, then report it
    assert out[0].state["round"] == 0 and out[1].key == core.keys.report(1)
    assert out[1].msg.round == 0 and out[1].msg.critic_s == pytest.approx(0.6 - 0.2)
    assert out[1].msg.steps_s == pytest.approx(0.6 - 0.3)  # T_c - 1 steps, from step 0's end (its W_2(0) at 0.3)


def test_agent_subscribes_to_its_neighbours_of_each_phase_only(problem):
    """Agent 1 on the alternating matchings: agent 2's W on the key of phase 0, agent 6's on phase 1's; every other
    key it reads is the clock, the batch and its own reward."""
    core, k = AgentCore(problem, 1, RUN), routes.Keys(RUN)
    assert sorted(core.subscriptions()) == sorted([k.round, k.live, k.resend, k.stop, k.batch, k.reward(1),
                                                   k.W(2, 0), k.W(6, 1)])


def test_give_up_mixes_without_missing_neighbour(problem):
    """After a deadline the agent mixes without the silent neighbour (its weight stays on the diagonal)."""
    from dnpg.wire.machine import Notice, Tick
    core = AgentCore(problem, 1, RUN)
    timeout = problem.scenario.runtime.step_timeout_s
    core.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, 7))), 0.0)
    z = np.zeros((3, 6), dtype=np.int64)
    T = pr.Tensor.of
    core.handle(path_batch(RUN, problem.world, z, z), 1.0)
    core.handle(pr.Reward(run=RUN, sender="env", round=0, agent=1, r=T(-0.5 * np.ones(3))), 1.0)
    assert core.handle(Tick(), 1.0 + timeout) == []  # not yet: the deadline is step 0's start + timeout
    out = core.handle(Tick(), 1.0 + timeout + 0.01)
    assert type(out[0]) is Notice and "no W from [2]" in out[0].text
    assert core.t == 1 and core.stats["missed"] == 1 and out[2].msg.step == 1
    assert out[1].msg.kind == "decision" and out[1].msg.entries == [{"what": "out", "round": 0, "step": 0, "agents": [2]}]


def test_serial_wire_codec_gives_same_bits(tmp_path):
    """dnpg sim with every message through the msgpack codec equals the object bus bit for bit."""
    p = Problem(load_scenario("scenarios/path-3-2-1.toml", ["train.rounds=3", "critic.T_c=5"]))
    a = run_serial(p, tmp_path / "a", progress=False)
    b = run_serial(p, tmp_path / "b", progress=False, wire=True)
    assert a["digests"] == b["digests"] and a["J_final"] == b["J_final"]


def test_agent_core_rejects_misfits(problem):
    """A well-formed message that does not fit the run (shape, round window, node range) is counted, never used."""
    core = AgentCore(problem, 1, RUN)
    core.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, 7))), 0.0)
    T = pr.Tensor.of
    W = lambda **kw: pr.WMsg(run=RUN, sender=kw.pop("sender", "agent/2"), **kw)  # noqa: E731
    assert rejected(core.handle(W(round=0, step=0, W=T(np.zeros((2, 2)))), 0)) == ["shape"]
    assert rejected(core.handle(W(round=5, step=0, W=T(problem.init.W0)), 0)) == ["window"]
    assert rejected(core.handle(W(round=0, step=99, W=T(problem.init.W0)), 0)) == ["window"]
    assert rejected(core.handle(W(round=0, step=1, W=T(problem.init.W0)), 0)) == ["phase"]  # 2 mixes with 1 at step 0
    assert rejected(core.handle(W(sender="agent/4", round=0, step=0, W=T(problem.init.W0)), 0)) == ["sender"]
    bad = np.full((3, 6), 7, dtype=np.int64)  # node 7 does not exist
    assert rejected(core.handle(path_batch(RUN, problem.world, bad, bad), 0)) == ["range"]
    assert rejected(core.handle(pr.Reward(run=RUN, sender="env", round=0, agent=1, r=T(np.zeros(4))), 0)) == ["shape"]
    assert core.rejected == {"shape": 2, "window": 2, "range": 1, "phase": 1, "sender": 1}
    assert core.inbox == {} and core.r.batch is None and core.r.reward is None


def test_agent_core_rejects_a_batch_with_a_robot_where_it_cannot_be():
    """3-2-1: robot 1 starts at b1 and can never be on c2; a Batch putting it there is out of range (its
    features do not exist under onehot-centered), counted and dropped."""
    p = Problem(load_scenario("scenarios/path-3-2-1.toml", ["critic.T_c=3", "actor.batch=3"]))
    core = AgentCore(p, 1, RUN)
    core.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=list(range(1, 7))), 0.0)
    w, T = p.world, pr.Tensor.of
    far = np.repeat(w.start[None], 3, 0)
    far[:, 0] = p.scenario.env.nodes.index("c2")
    assert not w.reachable_mask[0, far[0, 0]]
    zero = np.zeros_like(far)  # "stay" is valid everywhere
    assert rejected(core.handle(path_batch(RUN, w, far, zero), 0.0)) == ["range"]
    assert core.rejected == {"range": 1} and core.r.batch is None


def test_W_frames_are_reused_only_when_nothing_holds_them():
    """WFrames hands a frame out again only once no message, payload or view of it is held anywhere, never the busy
    one; a frame's message is the encoded frame itself, stamped with round, step and seq."""
    from dnpg.wire.wframe import WFrames
    frames = WFrames(RUN, "agent/1", [2, 3])
    a = frames.take()
    a.data[:] = np.arange(6.0)
    msg = frames.message(a, 4, 5, 6)
    assert frames.take() is not a  # its message is held
    back = pr.decode(bytes(pr.encode(msg)))
    assert (back.round, back.step, back.seq, back.sender) == (4, 5, 6, "agent/1")
    assert np.array_equal(np.frombuffer(back.W.data, "<f8"), np.arange(6.0))
    del msg
    payload = pr.encode(frames.message(a, 0, 0, 0))  # a resend buffer holds the payload: the frame's bytes
    assert frames.take() is not a
    del payload
    inbox = (np.frombuffer(a.msg.W.data, "<f8"), a.msg)  # a receiver's inbox (serial mode): a view and the message
    assert frames.take() is not a
    del inbox
    assert frames.take() is a and frames.take(busy=a) is not a
    assert len(frames.pool) == 2
