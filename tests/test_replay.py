"""A faulty ``dnpg run`` replays bit for bit (issue 26), end to end: 40 rounds of the 3-2-1 scenario with two agent
kills and restarts, one agent frozen past its lease and a router restart; ``dnpg sim --replay`` of its directory gives
its digests, J of every round and every per-step W_i(t) of its message log -- and with one recorded decision
corrupted, names the first difference: that agent, round and critic step."""
from __future__ import annotations

import json
import shutil

import pytest

from tests.e2e import dnpg

pytestmark = pytest.mark.e2e
ROUNDS = 40
SETS = ["--set", f"train.rounds={ROUNDS}", "--set", "critic.T_c=20", "--set", "runtime.resend_s=1.0",
        "--set", "runtime.lease_s=1.0"]
FAULTS = ('faults=[{round=22, action="kill", agents=[2]}, {round=22, action="restart", agents=[2], after_s=1.0}, '
          '{round=26, action="freeze", agents=[4]}, {round=26, action="thaw", agents=[4], after_s=2.5}, '
          '{round=30, action="kill", agents=[5]}, {round=30, action="restart", agents=[5], after_s=0.3}, '
          '{round=34, action="kill", target="router"}, {round=34, action="restart", target="router", after_s=1.0}]')


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("replay") / "run"
    try:
        dnpg("run", "scenarios/path-3-2-1.toml", "--out", str(run_dir), *SETS, "--set", FAULTS, "--quiet", timeout=400)
    finally:
        from tests.e2e import kill_all
        kill_all(run_dir)
    return run_dir


def replay(run_dir, out):
    p = dnpg("sim", "--replay", str(run_dir), "--out", str(out), "--json", "--quiet", check=False, timeout=300)
    assert p.returncode in (0, 1), p.stderr
    return json.loads(p.stdout), p


def test_faulty_run_replays_bit_for_bit(faulty_run, tmp_path):
    s = json.loads((faulty_run / "summary.json").read_text())
    rows = [json.loads(line) for line in open(faulty_run / "metrics.jsonl") if line.strip()]
    assert [r["round"] for r in rows] == list(range(ROUNDS))
    events = [e["event"] for e in s["process_events"]]
    assert events.count("kill") == 3 and events.count("restart") == 3 and "freeze" in events and "thaw" in events
    rep, p = replay(faulty_run, tmp_path / "replay")
    assert p.returncode == 0 and rep["equal"], rep
    assert rep["digests_equal"] and not rep["J_differ"] and rep["W_compared"] > 3000, rep
    dec = rep["decisions"]
    # the frozen agent's two neighbours mix it out of round 26 (it was live when the round began); whether a kill also
    # gives "out" entries depends on when it lands (between rounds, the round's live set records it instead)
    assert dec.get("agent out", 0) >= 2 and dec.get("agent resume") == 2 and dec.get("coord end", 0) >= 3, dec
    assert dec.get("agent stop", 0) + dec.get("agent skip", 0) >= 1, dec  # the frozen agent's round
    # the faults changed the bits: the plain serial run of the scenario is not the run
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(tmp_path / "sim"), *SETS, "--quiet")
    plain = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert plain["digests"] != s["digests"]
    from dnpg.run.replay import verdict
    assert verdict(rep)[0].endswith("equal to the run")


def test_a_corrupted_decision_is_named_as_the_first_difference(faulty_run, tmp_path):
    """A made-up decision -- agent 1 mixed out both its neighbours from critic step 3 of a round it went through
    undisturbed -- makes the replay differ, and the report names agent 1, that round and step 3."""
    copy = tmp_path / "run"
    shutil.copytree(faulty_run, copy, ignore=shutil.ignore_patterns("replay*", "checkpoints"))
    lines = [json.loads(x) for x in (copy / "decisions.jsonl").read_text().splitlines() if x.strip()]
    live = {e["round"]: set(e["live"]) for e in lines if e["who"] == "coord" and e["what"] == "round"}
    took = {e["round"]: set(e["reported"]) for e in lines if e["who"] == "coord" and e["what"] == "end"}
    mine = {e["round"] for e in lines if e["who"] == "agent/1"}
    k = next(r for r in range(21, ROUNDS - 1)  # agent 1 and its neighbours live, its report taken, nothing noted
             if {1, 2, 6} <= live.get(r, {1, 2, 6}) and 1 in took.get(r, {1}) and r not in mine)
    with open(copy / "decisions.jsonl", "a") as f:
        f.write(json.dumps({"who": "agent/1", "what": "out", "round": k, "step": 3, "agents": [2, 6]}) + "\n")
    rep, p = replay(copy, tmp_path / "replay")
    first = rep["first_difference"]
    assert p.returncode == 1 and not rep["equal"], rep
    assert (first["agent"], first["round"], first["critic_step"]) == (1, k, 3), first
    from dnpg.run.replay import verdict
    assert f"first difference: agent 1, round {k}, critic step 3: W_1(4)" in verdict(rep)[1]


@pytest.mark.parametrize("what", ["not a run", "unfinished", "another scenario", "a --set"])
def test_bad_replay_input_is_one_line_exit_2(faulty_run, tmp_path, what, capsys):
    from dnpg.cli import run_command
    args = {"not a run": ["--replay", str(tmp_path)],
            "unfinished": ["--replay", str(tmp_path / "half")],
            "another scenario": ["scenarios/path-1-1.toml", "--replay", str(faulty_run)],
            "a --set": ["--replay", str(faulty_run), "--set", "train.rounds=3"]}[what]
    if what == "unfinished":
        shutil.copytree(faulty_run, tmp_path / "half", ignore=shutil.ignore_patterns("replay*", "checkpoints", "*.mcap",
                                                                                   "summary.json"))
    assert run_command(["sim", *args, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    assert {"not a run": "not a run directory", "unfinished": "has not finished", "another scenario": "another scenario",
            "a --set": "the run's own scenario"}[what] in lines[0]
