"""Larger worlds: the 4-3-1 network (Monte Carlo J with a 95% interval) and the layered generator."""
from __future__ import annotations

import json

import pytest

from dnpg.model.config import load_scenario
from dnpg.model.problem import Problem
from tests.e2e import ROOT, dnpg

S431 = ROOT / "scenarios" / "path-4-3-1.toml"


def test_431_is_zhou_network_and_not_enumerable():
    p = Problem(load_scenario(S431))
    env, w = p.scenario.env, p.world
    assert env.nodes == [str(k) for k in range(8)] and env.destination == "7"
    assert env.edges == [(a, b) for a, b in [("0", "4"), ("1", "4"), ("1", "5"), ("2", "5"), ("2", "6"), ("3", "6"),
                                             ("4", "7"), ("5", "7"), ("6", "7")]]
    assert env.starts == ["0", "1", "2", "3"] * 3 and p.n == 12
    assert w.n_states == 3 ** 6 * 4 ** 6 and not w.enumerable


@pytest.mark.parametrize("cmd", [["baseline", str(S431), "--out", "{tmp}/b"], ["optimum", str(S431), "--json"]])
def test_exact_commands_refuse_431(tmp_path, cmd):
    p = dnpg(*[c.format(tmp=tmp_path) for c in cmd], check=False, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "too" in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "b").exists()


def test_431_sim_summary_has_monte_carlo_interval(tmp_path):
    out = tmp_path / "sim"
    dnpg("sim", str(S431), "--out", str(out), "--set", "train.rounds=2", "--set", "critic.T_c=5", "--quiet")
    s = json.loads((out / "summary.json").read_text())
    assert s["J_star"] is None and s["gap"] is None
    assert 0 < s["J_final_half_width"] < 0.01 and 0 < s["J_initial_half_width"] < 0.01
    assert -1.0 < s["J_final"] < 0.0


def test_exact_scenario_reports_zero_half_width(tmp_path):
    out = tmp_path / "sim"
    dnpg("sim", "scenarios/path-1-1.toml", "--out", str(out), "--set", "train.rounds=1", "--set", "critic.T_c=2",
         "--quiet")
    s = json.loads((out / "summary.json").read_text())
    assert s["J_final_half_width"] == 0.0 and s["J_star"] is not None


# ---- dnpg scenario layered ---------------------------------------------------------------------------------
def _structure(env) -> tuple:
    """Edges and starts with node names replaced by their index (names differ, structure must not)."""
    idx = {n: k for k, n in enumerate(env.nodes)}
    return [(idx[a], idx[b]) for a, b in env.edges], [idx[s] for s in env.starts], idx[env.destination]


@pytest.mark.parametrize("layers,agents,shipped", [("3-2-1", 6, "path-3-2-1"), ("4-3-1", 12, "path-4-3-1")])
def test_layered_reproduces_the_papers_networks(tmp_path, layers, agents, shipped):
    out = tmp_path / "g.toml"
    p = dnpg("scenario", "layered", "--layers", layers, "--agents", str(agents), "--out", str(out))
    assert f"{agents} agents" in p.stdout
    gen, ref = load_scenario(out), load_scenario(ROOT / "scenarios" / f"{shipped}.toml")
    assert _structure(gen.env) == _structure(ref.env)
    for section in ("model", "critic", "actor", "topology"):
        assert getattr(gen, section) == getattr(ref, section), section


def test_layered_48_agents(tmp_path):
    from dnpg.experiments.scenario_gen import check_file
    out = tmp_path / "g.toml"
    dnpg("scenario", "layered", "--layers", "6-5-4-3-2-1", "--agents", "48", "--out", str(out), "--seed", "7")
    p = check_file(out)
    env = p.scenario.env
    assert p.n == 48 and len(env.nodes) == 21 and p.scenario.train.seed == 7
    assert env.starts == [f"n0_{r % 6}" for r in range(48)]
    succ = {n: [b for a, b in env.edges if a == n] for n in env.nodes}
    pred = {n: [a for a, b in env.edges if b == n] for n in env.nodes}
    assert succ["d"] == [] and all(1 <= len(succ[n]) <= 2 for n in env.nodes if n != "d")
    assert all(pred[n] for n in env.nodes if not n.startswith("n0_"))
    assert all(int(b.split("_")[0][1:]) == int(a.split("_")[0][1:]) + 1 for a, b in env.edges if b != "d")
    assert not p.world.enumerable and p.scenario.train.eval_every == 10


def test_layered_is_deterministic_and_stdout_equals_file(tmp_path):
    out = tmp_path / "g.toml"
    a = dnpg("scenario", "layered", "--layers", "5-3-2-1", "--agents", "7").stdout
    dnpg("scenario", "layered", "--layers", "5-3-2-1", "--agents", "7", "--out", str(out))
    assert a == out.read_text() == dnpg("scenario", "layered", "--layers", "5-3-2-1", "--agents", "7").stdout


def test_layered_successor_rule():
    from dnpg.experiments.scenario_gen import successors
    assert [successors(j, 3, 2) for j in range(3)] == [[0], [0, 1], [1]]
    assert [successors(j, 4, 3) for j in range(4)] == [[0], [0, 1], [1, 2], [2]]
    assert [successors(j, 2, 2) for j in range(2)] == [[0], [1]]
    assert [successors(j, 5, 1) for j in range(5)] == [[0]] * 5


@pytest.mark.parametrize("args", [["--layers", "3-2"], ["--layers", "3-4-1"], ["--layers", "x-1"], ["--layers", "1"],
                                  ["--layers", "0-1"], ["--layers", "3-2-1", "--agents", "0"]])
def test_layered_bad_input_one_line_exit_2(args):
    if "--agents" not in args:
        args = args + ["--agents", "4"]
    p = dnpg("scenario", "layered", *args, check=False, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("error: ")
