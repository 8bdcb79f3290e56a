"""Larger worlds: the 4-3-1 network (Monte Carlo J with a 95% interval) and the layered generator."""
from __future__ import annotations

import json

import pytest

from dnpg.config import load_scenario
from dnpg.problem import Problem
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
