"""What timing decides, in-process: the agents' notes (dnpg.wire.decisions entries), their confirmation and their
checkpoint, the coordinator's ledger and liveness rules for restarts, the decisions file as a replay reads it, and
``dnpg sim --replay`` of a serial run: equal bits, and a corrupted decision named as the first difference."""
from __future__ import annotations

import json

import pytest

from agent.core import AgentCore
from coordinator.core import CoordCore
from coordinator.liveness import DOWN_AFTER_S, REJOIN_GRACE_S, Liveness
from dnpg.errors import UserError
from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from dnpg.run.replay import replay_run
from dnpg.run.serial import run_serial
from dnpg.wire import protocol as pr
from dnpg.wire.decisions import Decisions
from dnpg.run.serial import announce
from tests.numerics_common import path_batch

RUN = "t-replay"


@pytest.fixture(scope="module")
def problem():
    return Problem(load_scenario("scenarios/path-3-2-1.toml", ["critic.T_c=4", "actor.batch=4"]))


def start(a: AgentCore, k: int, live=range(1, 7), **kw) -> list:
    return a.handle(pr.RoundStart(run=RUN, sender="coord", round=k, live=list(live), **kw), 0.0)


def samples(a: AgentCore, problem, k: int) -> list:
    import numpy as np
    s, z = np.full((4, 6), 5, dtype=np.int64), np.zeros((4, 6), dtype=np.int64)  # every robot at the goal d
    out = a.handle(path_batch(RUN, problem.world, s, z, round=k), 0.0)
    return out + a.handle(pr.Reward(run=RUN, sender="env", round=k, agent=a.i, r=pr.Tensor.of(-0.5 * np.ones(4))), 0.0)


def decided(out: list) -> list[list[dict]]:
    return [ins.msg.entries for ins in out if getattr(getattr(ins, "msg", None), "kind", None) == "decision"]


def test_agent_notes_a_death_a_stop_a_skip_and_its_resume(problem):
    """Agent 1 (neighbours 2 and 6): a neighbour dies mid-round -> ``out`` before the W it shaped; counted out itself
    -> ``stop`` at its step; RoundStarts it never got -> ``skip``; a restored process -> ``resume``. Every entry goes
    again with the Report and each RoundStart until RoundStart.reported confirms it."""
    a = AgentCore(problem, 1, RUN)
    assert decided(start(a, 0)) == []  # round 0 of a fresh start: nothing to note
    samples(a, problem, 0)
    out = a.handle(pr.Live(run=RUN, sender="coord", round=0, live=[1, 3, 4, 5, 6]), 0.0)
    assert decided(out) == [[{"what": "out", "round": 0, "step": 0, "agents": [2]}]]
    assert [ins.msg.kind for ins in out if hasattr(ins, "msg")][:2] == ["decision", "W"]  # noted before W_1(1)
    assert a.notes.pending and "decisions" in a.checkpoint()
    # round 0 unfinished (no neighbour sends), a round it leaves at step 0 (counted out), RoundStarts 2..4 never come
    assert decided(start(a, 1))[-1][-1] == {"what": "stop", "round": 0, "step": 1}
    samples(a, problem, 1)
    out = a.handle(pr.Live(run=RUN, sender="coord", round=1, live=[2, 3, 4, 5, 6]), 0.0)
    assert decided(out)[-1][-1] == {"what": "stop", "round": 1, "step": 0}
    out = start(a, 5)
    assert {"what": "skip", "round": 2, "until": 5} in decided(out)[-1]
    pending = a.notes.pending
    assert [(e["what"], e["round"]) for e in pending] == [("out", 0), ("stop", 0), ("stop", 1), ("skip", 2)]
    b = AgentCore(problem, 1, RUN)
    b.restore(a.checkpoint())
    out = start(b, 7)
    assert decided(out)[-1][-1] == {"what": "resume", "round": 7, "ckpt": a.done_round}
    # confirmation: the Report of round 7 carries them, RoundStart(8).reported names agent 1
    b.notes.report(7)
    start(b, 8, reported=[1, 2])
    assert b.notes.pending == []


def test_a_re_requested_round_start_without_the_agent_is_noted(problem):
    a = AgentCore(problem, 3, RUN)
    start(a, 0)
    samples(a, problem, 0)
    out = start(a, 1, live=[1, 2, 4, 5, 6], again=True)  # it never got RoundStart(1) with itself live
    assert {"what": "stop", "round": 1, "step": -1} in decided(out)[-1]
    fresh = AgentCore(problem, 3, RUN)  # a new process sits out the round its former one died in: nothing to note
    assert decided(start(fresh, 1, live=[1, 2, 4, 5, 6], again=True)) == []


def test_liveness_a_quick_restart_is_a_death_and_a_router_restart_is_not():
    lv = Liveness(2)
    lv.link(True, 0.0)
    lv.token("agent/1", True, 0.0)
    lv.token("agent/2", True, 0.0)
    lv.token("agent/1", False, 1.0)
    lv.token("agent/1", True, 1.0 + DOWN_AFTER_S / 10)  # back long before DOWN_AFTER_S: a new process
    assert lv.changes({1, 2}, 1.0 + DOWN_AFTER_S / 5) == ([], [1])
    assert lv.changes({2}, 1.1) == ([1], [])
    for name in ("agent/1", "agent/2"):  # the router goes: every token, then the link
        lv.token(name, False, 2.0)
    lv.link(False, 2.01)
    lv.link(True, 3.0)
    for name in ("agent/1", "agent/2"):
        lv.token(name, True, 3.1)
    assert lv.changes({1, 2}, 3.2) == ([], [])


def test_liveness_of_a_restarted_coordinator_counts_a_missing_token_as_dead():
    lv = Liveness(2)
    lv.restarted(10.0)
    lv.token("agent/1", True, 10.0)  # agent 2's token never comes
    lv.link(True, 10.05)
    assert lv.changes({1, 2}, 10.05 + REJOIN_GRACE_S / 2) == ([], [])
    assert lv.changes({1, 2}, 10.1 + REJOIN_GRACE_S) == ([], [2])


def test_decisions_file_as_the_replay_reads_it():
    lines = [{"who": "agent/2", "what": "out", "round": 4, "step": 1, "agents": [3]},
             {"who": "agent/2", "what": "out", "round": 4, "step": 3, "agents": []},
             {"who": "agent/5", "what": "skip", "round": 6, "until": 9},
             {"who": "agent/5", "what": "stop", "round": 9, "step": 2},
             {"who": "coord", "what": "round", "round": 6, "live": [1, 2], "isolated": []},
             {"who": "coord", "what": "round", "round": 6, "live": [1, 2, 3], "isolated": [4]},  # the last one counts
             {"who": "coord", "what": "end", "round": 6, "live": [1, 2], "reported": [1, 2, 3]},
             {"who": "env", "what": "stale", "round": 7, "stale": {"4": 5}},
             {"who": "agent/4", "what": "resume", "round": 8, "ckpt": 5},
             {"who": "coord", "what": "event", "round": 6, "event": "dead", "agents": [4]}]
    d = Decisions.parse("\n".join(json.dumps(e) for e in lines), 6, 5, 20)
    assert d.missing(2, 4) == {1: frozenset({3}), 2: frozenset({3})} and d.missing(2, 5) == {}
    assert [d.stop(5, k) for k in (5, 6, 8, 9)] == [None, -1, -1, 2]
    assert d.live(6) == [1, 2, 3] and d.isolated(6, []) == [4] and d.live(7) == [1, 2, 3, 4, 5, 6]
    assert d.live_end(6) == [1, 2] and d.reported(6) == [1, 2, 3] and d.reported(7) == list(range(1, 7))
    assert d.stale(7) == {4: 5} and d.thetas_needed() == {(4, 5)}
    assert d.resume(4, 8) == 5 and d.checkpoints_needed() == {(4, 5)}
    assert d.count()["coord round"] == 1 and "coord event" not in d.count()
    with pytest.raises(ValueError):
        Decisions.parse("[1, 2]\n", 6, 5, 20)


def test_coordinator_records_the_live_set_it_started_a_round_with(problem):
    c = CoordCore(problem, RUN)
    announce(c, 0.0)
    c.handle(pr.Decision(run=RUN, sender="agent/3", round=0, entries=[{"what": "out", "round": 0, "step": 1,
                                                                       "agents": [2]}]), 0.0)
    out = c.handle(pr.Decision(run=RUN, sender="agent/3", round=0, entries=[{"what": "out", "round": 0, "step": 1,
                                                                             "agents": [2]}]), 0.1)
    assert not any(type(i).__name__ == "Decided" for i in out)  # the same entry again: written once
    out = c.agent_down(2, 0.2)
    lines = [e for i in c._conclude(out, 0.2) if type(i).__name__ == "Decided" for e in i.entries]
    assert {"who": "coord", "what": "event", "round": 0, "event": "dead", "agents": [2]}.items() <= lines[0].items()


def test_serial_replay_equals_and_a_corrupted_decision_is_named(problem, tmp_path):
    """dnpg sim --replay of a serial run (recorded, so the per-step W digests are there) gives its bits; one made-up
    decision -- agent 4 mixed out agent 3 from critic step 2 of round 3 -- is named as the first difference."""
    p = Problem(load_scenario("scenarios/path-3-2-1.toml", ["critic.T_c=6", "train.rounds=6"]))
    run_dir = tmp_path / "sim"
    run_serial(p, run_dir, progress=False, record="sample", record_every=1)
    rep = replay_run(run_dir, tmp_path / "replay", progress=False)
    assert rep["equal"] and rep["W_compared"] == 6 * 6 * 6 and rep["first_difference"] is None
    with open(run_dir / "decisions.jsonl", "a") as f:
        f.write(json.dumps({"who": "agent/4", "what": "out", "round": 3, "step": 2, "agents": [3]}) + "\n")
    rep = replay_run(run_dir, tmp_path / "replay2", progress=False)
    first = rep["first_difference"]
    assert not rep["equal"] and (first["agent"], first["round"], first["critic_step"]) == (4, 3, 2), first
    with pytest.raises(UserError, match="another scenario"):
        replay_run(run_dir, tmp_path / "r3", scenario="scenarios/path-1-1.toml", progress=False)
    with pytest.raises(UserError, match="not a run directory"):
        replay_run(tmp_path / "replay" / "logs", tmp_path / "r4", progress=False)


def test_logs_stats_expects_no_W_of_a_step_whose_only_neighbour_was_dead(tmp_path):
    """dnpg logs stats: agent 3 dead in round 1 -- its own steps and those of agent 2 whose only neighbour of the step
    was agent 3 are not counted as missing; every step of round 0 (nobody dead) is expected."""
    from dnpg.msglog.stats import expected_W_steps
    (tmp_path / "config.toml").write_text(open("scenarios/path-3-2-1.toml").read() + "\n")
    p = Problem(load_scenario(tmp_path / "config.toml"))
    T_c = p.scenario.critic.T_c
    got = expected_W_steps(tmp_path, {0: (frozenset(), False, None), 1: (frozenset(), False, frozenset({1, 2, 4, 5, 6}))})
    assert all((1, t) not in got[3] for t in range(T_c)) and all((0, t) in got[3] for t in range(T_c))
    only3 = [t for t in range(T_c) if set(p.schedule.graph_at(T_c + t).neighbours(2)) == {3}]
    assert only3 and all((1, t) not in got[2] for t in only3)
    assert all((1, t) in got[2] for t in range(T_c) if t not in only3)


def test_dashboard_service_list_shows_the_recorder(tmp_path):
    import os
    import subprocess
    from dnpg.dashboard import state as ds
    gone = subprocess.Popen(["true"])
    gone.wait()
    procs = [{"role": r, "id": 0, "pid": os.getpid(), "current": True} for r in ("router", "coordinator", "envserver")]
    procs.append({"role": "recorder", "id": 0, "pid": gone.pid, "current": True})
    (tmp_path / "config.toml").write_text(open("scenarios/path-3-2-1.toml").read())
    (tmp_path / "metrics.jsonl").write_text("")
    (tmp_path / "processes.json").write_text(json.dumps(procs))
    v = ds.RunView(tmp_path)
    v.poll()
    assert v.state()["services"] == {"router": "up", "coordinator": "up", "envserver": "up", "recorder": "down"}
