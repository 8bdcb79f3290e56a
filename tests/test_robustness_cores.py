"""The failure rules in the sans-IO cores: live sets, rejoin, isolation plans, re-requests, checkpoints."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent.core import AgentCore
from coordinator.core import CoordCore
from coordinator.isolation import IsolationPlan
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.run.serial import announce
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.machine import Checkpoint, Defer, Finished, Link, Publish, Tick, Token
from envserver.core import EnvCore

RUN = "t"


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario("scenarios/path-3-2-1.toml", ["critic.T_c=4", "actor.warmup=0"]))


def report(i: int, k: int, **kw) -> pr.Report:
    return pr.Report(run=RUN, sender=f"agent/{i}", round=k, td_error=0.0, critic_s=0.0,
                     theta_digest="0" * 64, W_digest="1" * 64, **kw)


def pubs(outs) -> list[Publish]:
    return [o for o in outs if type(o) is Publish]


def kinds(outs):
    """The kinds of the messages among a core's instructions."""
    return [type(o.msg).__name__ for o in pubs(outs)]


def evaluation(k: int) -> pr.Eval:
    return pr.Eval(run=RUN, sender="env", round=k, J=-0.15, consensus_error=0.0, forward_prob=[0.5] * 6)


def started(problem) -> tuple[CoordCore, Publish]:
    """A coordinator to which every process has announced itself: round 0 is out, and its Eval(0) is in."""
    c = CoordCore(problem, RUN)
    (start,) = pubs(announce(c, 0.0))
    assert kinds(c.handle(evaluation(0), 0.0)) == []
    return c, start


def test_coordinator_drops_a_dead_agent_mid_round_and_rejoins_it_at_the_boundary(problem):
    c, start = started(problem)
    assert start.msg.live == [1, 2, 3, 4, 5, 6]
    for i in (1, 2, 4, 5, 6):
        assert kinds(c.handle(report(i, 0), 0.1)) == []  # agent 3 has not reported: round 0 is still open
    out = c.agent_down(3, 0.2)
    assert kinds(out) == ["Live", "RoundStart"]
    assert out[0].msg.live == [1, 2, 4, 5, 6] and out[1].msg.round == 1 and out[1].msg.live == [1, 2, 4, 5, 6]
    assert kinds(c.agent_up(3, 0.3)) == []  # rejoins at the next boundary, not in round 1
    c.handle(evaluation(1), 0.35)
    for i in (1, 2, 4, 5, 6):
        out = c.handle(report(i, 1), 0.4)
    assert kinds(out) == ["RoundStart"] and pubs(out)[0].msg.live == [1, 2, 3, 4, 5, 6]
    assert [e["event"] for e in c.events] == ["dead", "rejoins"]


def test_coordinator_report_already_in_keeps_the_agent_in_its_round(problem):
    c, _ = started(problem)
    c.handle(report(3, 0), 0.1)
    assert kinds(c.agent_down(3, 0.2)) == []  # it finished round 0 before dying
    assert c.round_live[0] == [1, 2, 3, 4, 5, 6]


def test_coordinator_waits_for_a_live_agent(problem):
    c, _ = started(problem)
    for i in range(1, 7):
        c.agent_down(i, 0.1)
    assert c.round == 1 and c.pending_start == 1  # nobody to train: round 1 waits
    out = c.agent_up(4, 0.5)
    assert kinds(out) == ["RoundStart"] and pubs(out)[0].msg.live == [4]


def test_coordinator_resends_a_stalled_round_only_after_resend_s(problem):
    c, _ = started(problem)
    tick = lambda t: c.handle(Tick(), t)  # noqa: E731
    assert kinds(tick(c.resend_s - 0.01)) == []
    out = pubs(tick(c.resend_s + 0.01))
    assert kinds(out) == ["RoundStart", "Live", "Resend"] and out[2].msg.round == 0
    assert kinds(tick(c.resend_s + 0.02)) == []  # not again at once
    # a long first round is not a lost one: each re-request doubles the wait for the next
    t1 = c.resend_s + 0.01
    assert kinds(tick(t1 + 2 * c.resend_s - 0.01)) == []
    t2 = t1 + 2 * c.resend_s + 0.01
    assert kinds(tick(t2)) == ["RoundStart", "Live", "Resend"]
    assert kinds(tick(t2 + 4 * c.resend_s - 0.01)) == []
    assert kinds(tick(t2 + 4 * c.resend_s + 0.01)) == ["RoundStart", "Live", "Resend"]


def test_coordinator_starts_once_everyone_is_announced_and_gives_up_after_the_timeouts(problem):
    """Round 0 waits for the envserver's and every agent's token; missing ones past runtime.start_timeout_s end the
    coordinator (exit 3, naming them); a round with no row for runtime.round_timeout_s ends it with exit 4."""
    rt = problem.scenario.runtime
    c = CoordCore(problem, RUN)
    c.handle(Link(True), 0.0)
    for name in ["env/0", "agent/1", "agent/2", "agent/3", "agent/4", "agent/5"]:
        assert kinds(c.handle(Token(name, True), 0.1)) == []
    assert c.handle(Tick(), rt.start_timeout_s - 0.1) == []
    assert kinds(c.handle(Token("agent/6", True), 0.2)) == ["RoundStart"]
    late = CoordCore(problem, RUN)
    late.handle(Token("env/0", True), 0.0)
    (fin,) = late.handle(Tick(), rt.start_timeout_s + 0.1)
    assert type(fin) is Finished and fin.code == 3 and "agent/1" in fin.reason and "env/0" not in fin.reason
    out = c.handle(Tick(), 0.2 + rt.round_timeout_s + 0.1)
    assert [type(o) for o in out] == [Finished] and out[0].code == 4 and "stalled" in out[0].reason


def test_coordinator_liveness_from_tokens_and_the_router_link(problem):
    """A token gone while the link is up: dead after DOWN_AFTER_S. Every token gone with the link (router restart):
    nothing concluded; back within the grace period: still alive; not back: dead."""
    from coordinator.liveness import DOWN_AFTER_S, REJOIN_GRACE_S
    c, _ = started(problem)
    assert kinds(c.handle(Token("agent/3", False), 1.0)) == []
    assert kinds(c.handle(Tick(), 1.0 + DOWN_AFTER_S - 0.01)) == []
    assert kinds(c.handle(Tick(), 1.0 + DOWN_AFTER_S + 0.01)) == ["Live"] and 3 not in c.alive
    c.handle(Link(False), 2.0)
    for i in (1, 2, 4, 5, 6):
        c.handle(Token(f"agent/{i}", False), 2.0)
    c.handle(Tick(), 9.0)
    assert c.alive == {1, 2, 4, 5, 6}  # link down: nothing concluded
    c.handle(Link(True), 10.0)
    for i in (1, 2, 4, 5):
        c.handle(Token(f"agent/{i}", True), 10.5)
    assert c.alive == {1, 2, 4, 5, 6}
    c.handle(Tick(), 10.0 + REJOIN_GRACE_S + 0.01)
    assert c.alive == {1, 2, 4, 5}  # agent 6 never came back
    c.handle(Token("agent/3", True), 12.0)
    assert c.alive == {1, 2, 3, 4, 5}


def test_coordinator_isolate_heal_and_bad_requests(problem):
    c, _ = started(problem)
    ctl = lambda action, agents, first=None, last=None: pubs(c.handle(  # noqa: E731
        pr.Control(run=RUN, sender="cli", round=0, action=action, agents=agents, first=first, last=last, request="r"),
        0.1))
    (ack,) = ctl("isolate", [2, 5])
    assert ack.msg.ok and ack.msg.first == 1
    (bad,) = ctl("isolate", [9])
    assert not bad.msg.ok and "unknown agent id 9" in bad.msg.detail
    (empty,) = ctl("isolate", [1], 0, 1)
    assert not empty.msg.ok and "empty" in empty.msg.detail
    for i in range(1, 7):
        out = pubs(c.handle(report(i, 0), 0.2))
    assert out[-1].msg.isolated == [2, 5]
    (ack,) = ctl("heal", [5])
    c.handle(evaluation(1), 0.25)
    for i in range(1, 7):
        out = pubs(c.handle(report(i, 1), 0.3))
    assert out[-1].msg.round == 2 and out[-1].msg.isolated == [2]
    (ack,) = ctl("stop", [])
    assert ack.msg.ok and c.K == 3


def test_coordinator_checkpoint_restore_keeps_pending_reports(problem):
    c, _ = started(problem)
    c.handle(report(1, 0), 0.1)
    state = c.checkpoint(0.2)
    d = CoordCore(problem, RUN)
    d.restore(state, 10.0, written=-1)
    assert d.round == 0 and set(d.reports[0]) == {1}
    assert kinds(d.handle(Tick(), 10.0)) == ["RoundStart", "Live", "Resend"]  # re-requests at once
    for i in range(2, 7):
        out = d.handle(report(i, 0), 10.1)
    assert kinds(out) == ["RoundStart"] and pubs(out)[0].msg.round == 1
    assert type(out[0]).__name__ == "Checkpoint"  # a round boundary: checkpoint (and status) before the messages


def test_isolation_plan_intervals():
    plan = IsolationPlan([6])
    plan.isolate([2, 5], 3, 7)
    plan.isolate([1], 4)
    plan.heal([1, 5], 6)
    assert plan.at(2) == {6} and plan.at(3) == {2, 5, 6} and plan.at(5) == {1, 2, 5, 6}
    assert plan.at(6) == {2, 6} and plan.at(7) == {6}
    again = IsolationPlan([6])
    again.restore(plan.state())
    assert all(again.at(k) == plan.at(k) for k in range(10))


def test_agent_with_a_dead_neighbour_mixes_doubly_stochastic(problem):
    a = AgentCore(problem, 1, RUN)
    a.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=[1, 3, 4, 5, 6]), 0.0)
    sched = problem.schedule
    for t in range(sched.period):
        row = a._row(t)
        assert 2 not in [j for j, _ in row]
        assert math.isclose(sum(w for _, w in row), 1.0, rel_tol=0, abs_tol=1e-15)
        W = sched.weights_at(t, (), {(1, 2), (2, 3), (2, 4), (2, 5), (2, 6)})
        assert np.allclose(W.sum(0), 1) and np.allclose(W.sum(1), 1) and np.allclose(W, W.T)


def test_agent_sits_out_a_round_it_is_not_live_in(problem):
    a = AgentCore(problem, 2, RUN)
    assert a.handle(pr.RoundStart(run=RUN, sender="coord", round=0, live=[1, 3, 4, 5, 6]), 0.0) == []
    assert a.waiting_for() == set()


def test_agent_restored_from_checkpoint_continues_from_it(problem):
    a = AgentCore(problem, 4, RUN)
    a.theta = a.theta + 0.25
    a.W[:] = a.W * 1.5  # W_i lives in its frame
    a.done_round = 7
    a.stats["W_mixed"] = 11
    b = AgentCore(problem, 4, RUN)
    b.restore(a.checkpoint())
    assert np.array_equal(b.theta, a.theta) and np.array_equal(b.W, a.W) and b.round == 7
    assert kinds(b.handle(pr.RoundStart(run=RUN, sender="coord", round=5, live=[1, 2, 3, 4, 5, 6]), 0.0)) == []  # old
    decision, theta = b.handle(pr.RoundStart(run=RUN, sender="coord", round=9, live=[1, 2, 3, 4, 5, 6]), 0.0)
    assert decision.msg.entries == [{"what": "resume", "round": 9, "ckpt": 7}]  # recorded: where it rejoined from
    assert np.array_equal(theta.msg.theta.numpy(), a.theta) and b.resumed_from == 7
    assert theta.msg.W.numpy().tobytes() == a.W.tobytes()


def test_envserver_uses_the_last_policy_of_an_agent_that_died(problem):
    env = EnvCore(problem, RUN)
    init = problem.init
    start = pr.RoundStart(run=RUN, sender="coord", round=0, live=[1, 2, 3, 4, 5, 6])
    theta = lambda i, k: pr.Theta(run=RUN, sender=f"agent/{i}", round=k, theta=pr.Tensor.of(init.theta0(i)),
                                  W=pr.Tensor.of(init.W0))
    env.handle(start, 0.0)
    for i in range(1, 6):
        assert env.handle(theta(i, 0), 0.0) == []  # waits for agent 6
    out = env.handle(pr.Live(run=RUN, sender="coord", round=0, live=[1, 2, 3, 4, 5]), 0.0)
    assert kinds(out) == ["Batch"] + ["Reward"] * problem.n  # rewards go to every robot, the batch first
    assert [type(o) for o in out[-2:]] == [Checkpoint, Defer]  # checkpointed after what it published; then J
    killed = EnvCore(problem, RUN)  # an envserver that died between its samples and its evaluation ...
    killed.restore(out[-2].state)
    (owed,) = killed.resume()  # ... still owes the Eval, from its checkpoint
    (owed_ev,) = pubs(killed.handle(owed.event, 0.0))
    ev = env.handle(out[-1].event, 0.0)
    assert owed_ev.msg.J == pubs(ev)[0].msg.J and owed_ev.msg.consensus_error == pubs(ev)[0].msg.consensus_error
    assert kinds(ev) == ["Eval"] and type(ev[-1]) is Checkpoint
    ref = EnvCore(problem, RUN)
    ref.handle(start, 0.0)
    for i in range(1, 7):
        ref_out = ref.handle(theta(i, 0), 0.0)
    (ref_ev,) = pubs(ref.handle(ref_out[-1].event, 0.0))
    assert pubs(ev)[0].msg.J == ref_ev.msg.J  # agent 6's robot ran its last (here: initial) policy
    state = env.checkpoint()
    again = EnvCore(problem, RUN)
    again.restore(state)
    assert 0 in again.evaluated and 0 in again.sampled and set(again.last) == {1, 2, 3, 4, 5}


def test_node_resend_republishes_the_rounds_messages_and_only_the_last_W(problem):
    """A Resend costs a handful of messages: every non-W message of the last two rounds, and of the
    W_i(t) stream only the last ``w_keep`` (what a stuck neighbour can be waiting for)."""
    from dnpg.net.node import Node

    class FakeShell:
        def __init__(self):
            self.puts = []

        def put(self, key, payload):
            self.puts.append((key, pr.decode(payload)))

    shell = FakeShell()
    node = Node.detached(None, RUN, shell.put, resend=True, w_keep=3)  # only the resend buffer is under test
    keys = routes.Keys(RUN)
    W = problem.init.W0.numpy().tobytes()
    for k in range(3):
        node._run([Publish(keys.theta(1), pr.Theta.model_construct(
            v=pr.VERSION, run=RUN, sender="agent/1", round=k, step=0, seq=k, kind="theta",
            theta=pr.Tensor.of(problem.init.theta0(1)), W=pr.Tensor.of(problem.init.W0)))])
        node._run([Publish(keys.W(1, t % 2), pr.w_message(RUN, "agent/1", k, t, 100 * k + t, W,
                                                          list(problem.init.W0.shape))) for t in range(50)])
    shell.puts.clear()
    node._resend(pr.Resend.model_construct(v=pr.VERSION, run=RUN, sender="coord/0", round=2, step=0, seq=1,
                                           kind="resend"))
    got = [(m.kind, m.round, m.step) for _, m in shell.puts]
    assert got == [("theta", 1, 0), ("theta", 2, 0), ("W", 2, 47), ("W", 2, 48), ("W", 2, 49)]
    assert node.resent == 5


def test_coordinator_starts_no_round_before_the_last_ones_evaluation(problem):
    """Round k+1 waits for Eval(k) as well as every Report(k): an Eval lost with a killed envserver stalls the
    round (and is re-requested) instead of leaving its row unwritten while later rounds run on."""
    c = CoordCore(problem, RUN)
    announce(c, 0.0)
    for i in range(1, 7):
        assert kinds(c.handle(report(i, 0), 0.1)) == []  # every report of round 0, no Eval(0) yet
    out = c.handle(evaluation(0), 0.2)
    assert kinds(out) == ["RoundStart"] and pubs(out)[0].msg.round == 1
    for i in range(1, 7):
        c.handle(report(i, 1), 0.3)
    assert c.round == 1  # Eval(1) lost: round 2 waits ...
    assert "Resend" in kinds(c.handle(Tick(), 0.3 + 10 * max(c.resend_s, 1.0)))  # ... and it is re-requested
    assert pubs(c.handle(evaluation(1), 30.0))[-1].msg.round == 2


def test_node_write_ahead_checkpoints_what_it_publishes_before_putting_it(problem):
    """The envserver's node (write_ahead): the Publishes before a Checkpoint are in the resend buffer it checkpoints, and
    are put only after the checkpoint is written; a node without it puts at once."""
    from dnpg.net.node import Node

    events = []

    class FakeShell:
        def put(self, key, payload):
            events.append(("put", pr.decode(payload).kind))

    for write_ahead in (True, False):
        events.clear()
        node = Node.detached(None, RUN, FakeShell().put, resend=True, w_keep=3)
        node.write_ahead = write_ahead
        node.on = {Checkpoint: lambda ins: events.append(("checkpoint", [k for k, _, _ in node.sent]))}
        node._run([Publish(routes.Keys(RUN).eval, evaluation(3)), Checkpoint({}), Publish(routes.Keys(RUN).eval,
                                                                                     evaluation(4))])
        if write_ahead:
            assert events == [("checkpoint", [3]), ("put", "eval"), ("put", "eval")]
        else:
            assert events == [("put", "eval"), ("checkpoint", [3]), ("put", "eval")]


def test_coordinator_refuses_a_process_that_computes_other_bits(problem):
    """A Report or an Eval whose numerics fingerprint is not the coordinator's stops the run (exit 5, Stop, one line
    naming the process); the agents' and envserver's own fingerprint passes, and a message without one is not judged."""
    from dnpg.model.probe import fingerprint
    from dnpg.wire.machine import Finished
    for who in ("agent 3", "envserver"):
        c = CoordCore(problem, RUN)
        pubs(announce(c, 0.0))
        good = pr.Eval(run=RUN, sender="env", round=0, J=-0.15, consensus_error=0.0, forward_prob=[0.5] * 6,
                       numerics=fingerprint() if who == "agent 3" else "fedcba9876543210")
        out = c.handle(good, 0.05)
        if who == "agent 3":
            assert kinds(out) == []
            assert kinds(c.handle(report(1, 0, numerics=fingerprint()), 0.1)) == []
            assert kinds(c.handle(report(2, 0), 0.1)) == []  # no fingerprint: not judged
            out = c.handle(report(3, 0, numerics="0123456789abcdef"), 0.2)
        fin = [o for o in out if type(o) is Finished]
        assert len(fin) == 1 and fin[0].code == 5 and "other bits" in fin[0].reason and "\n" not in fin[0].reason
        assert who in fin[0].reason and kinds(out)[-1] == "Stop" and c.finished
        assert c.events[-1]["event"] == "numerics mismatch"
        assert kinds(c.handle(report(4, 0, numerics="0123456789abcdef"), 0.3)) == []  # refused once
