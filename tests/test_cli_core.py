"""The ``dnpg`` console script on the algorithm core: optimum, bad input, sim determinism, baseline.

Every command is a real subprocess of .venv/bin/dnpg (timeout 120 s). They are independent, so one
module fixture runs them all up front, one per core at a time, and the tests below read the results.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dnpg.model.config import load_scenario

ROOT = Path(__file__).resolve().parent.parent
DNPG = ROOT / ".venv" / "bin" / "dnpg"
if not DNPG.exists():  # fall back to the interpreter running the tests
    DNPG = Path(sys.executable).parent / "dnpg"
S11, S321 = ROOT / "scenarios" / "path-1-1.toml", ROOT / "scenarios" / "path-3-2-1.toml"
HEX64 = re.compile(r"^[0-9a-f]{64}$")
ROW_KEYS = {"round", "wall_s", "J", "grad_norm", "consensus_error", "td_error"}
SUMMARY_KEYS = {"rounds", "J_initial", "J_final", "J_star", "gap", "wall_s", "digests"}


@dataclass
class Result:
    args: list[str]
    rc: int
    out: str
    err: str


def run(args: list[str]) -> Result:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # tiny tensors: spare the 2 cores the idle OpenMP spinning
    proc = subprocess.Popen([str(DNPG), *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"dnpg {' '.join(args)} timed out\n{err}")
    return Result(args, proc.returncode, out, err)


ENV_OK = """[env]
nodes = ["a", "b", "d"]
edges = [["a", "d"], ["b", "d"]]
destination = "d"
starts = ["a", "b"]
"""

# name -> (scenario text (str, bytes, or None for ENV_OK), command after "dnpg", a fragment the error line must
# contain). "{path}" is the scenario file written for the case, "{tmp}" the case's scratch directory.
OPT = ["optimum", "{path}", "--json"]
BAD = {
    "unknown-node": (ENV_OK.replace('["b", "d"]]', '["b", "x"]]'), OPT, "unknown node 'x'"),
    "cycle": (ENV_OK.replace('[["a", "d"], ["b", "d"]]', '[["a", "b"], ["b", "a"], ["b", "d"]]'), OPT, "cycle"),
    "missing-start": (ENV_OK.replace('starts = ["a", "b"]', 'starts = ["a", "zz"]'), OPT, "start node 'zz'"),
    "gamma-1": (ENV_OK + "gamma = 1.0\n", OPT, "gamma"),
    "gamma-0": (ENV_OK + "gamma = 0\n", OPT, "gamma"),
    "unreachable": (ENV_OK.replace('[["a", "d"], ["b", "d"]]', '[["a", "d"]]'), OPT, "unreachable"),
    "invalid-toml": ("[env\nnodes = [\n", OPT, "TOML"),
    "missing-env": ("[model]\nm = 4\n", OPT, "env"),
    "unknown-env-key": (ENV_OK + "speed = 3\n", OPT, "env.speed"),
    "bad-set-value": (None, OPT + ["--set", "model.p=0.3"], "model.p"),
    "unknown-topology": (ENV_OK + '[topology]\nkind = "hypercube"\n', OPT, "topology.kind"),
    "no-such-file": ("", OPT, "does-not-exist.toml"),
    "not-enumerable": ("""[env]
nodes = ["b1", "b2", "b3", "b4", "c1", "c2", "c3", "d"]
edges = [["b1", "c1"], ["b2", "c1"], ["b2", "c2"], ["b3", "c2"], ["b3", "c3"], ["b4", "c3"],
         ["c1", "d"], ["c2", "d"], ["c3", "d"]]
destination = "d"
starts = ["b1", "b2", "b3", "b4", "b1", "b2", "b3", "b4", "b1", "b2", "b3", "b4"]
""", OPT, "enumerate"),
    # found by these tests (see the report): an undecodable file, an --out that is a file, a usage error
    "non-utf8": (b'[env]\nnodes = ["a\xff", "d"]\n', OPT, "utf"),
    "out-is-a-file": (None, ["sim", "{path}", "--out", "{tmp}/occupied", "--set", "train.rounds=1", "--quiet"],
                      "occupied"),
    "unknown-option": (None, OPT + ["--bogus"], "--bogus"),
}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Run every command of this module (one per core at a time) and return name -> Result, plus the run directories."""
    tmp = tmp_path_factory.mktemp("cli")
    jobs: dict[str, list[str]] = {
        "optimum-321": ["optimum", str(S321), "--json"],
        "optimum-11": ["optimum", str(S11), "--json"],
        "sim-D1": ["sim", str(S11), "--out", str(tmp / "D1"), "--set", "train.rounds=5", "--quiet"],
        "sim-D2": ["sim", str(S11), "--out", str(tmp / "D2"), "--set", "train.rounds=5", "--quiet"],
        "sim-seed1": ["sim", str(S11), "--out", str(tmp / "S1"), "--set", "train.rounds=5", "--set", "train.seed=1",
                      "--quiet"],
        "baseline": ["baseline", str(S11), "--out", str(tmp / "B"), "--set", "train.rounds=50", "--quiet"],
    }
    for name, (text, cmd, _) in BAD.items():
        case = tmp / "bad" / name
        case.mkdir(parents=True)
        path = case / f"{name}.toml"
        if name == "no-such-file":
            path = case / "does-not-exist.toml"
        elif isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(ENV_OK if text is None else text)
        (case / "occupied").write_text("a file, not a directory\n")
        jobs[f"bad-{name}"] = [c.replace("{path}", str(path)).replace("{tmp}", str(case)) for c in cmd]
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        futs = {k: pool.submit(run, v) for k, v in jobs.items()}
        res = {k: f.result() for k, f in futs.items()}
    res["dirs"] = {"D1": tmp / "D1", "D2": tmp / "D2", "S1": tmp / "S1", "B": tmp / "B"}
    return res


def ok(r: Result) -> Result:
    assert r.rc == 0, f"dnpg {' '.join(r.args)} exited {r.rc}\n{r.err}"
    return r


def read_run(d: Path) -> tuple[dict, list[dict]]:
    summary = json.loads((d / "summary.json").read_text())
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return summary, rows


# ------------------------------------------------------------------ optimum

@pytest.mark.parametrize("key,states,Ju,Js", [("optimum-321", 1296, -0.170345203159, -0.1185),
                                              ("optimum-11", 64, -0.110364787237, -0.092222222222)])
def test_optimum_json(results, key, states, Ju, Js):
    """`dnpg optimum SCENARIO --json` prints exactly {"states", "J_uniform", "J_star"} with the reference values (1e-9)."""
    r = ok(results[key])
    data = json.loads(r.out)
    assert set(data) == {"states", "J_uniform", "J_star"}
    assert data["states"] == states
    assert data["J_uniform"] == pytest.approx(Ju, abs=1e-9)
    assert data["J_star"] == pytest.approx(Js, abs=1e-9)


# ------------------------------------------------------------------ bad input

@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_input_is_one_line_exit_2(results, name):
    """Malformed scenario or override: exit code 2, exactly one stderr line naming the problem, no traceback."""
    r = results[f"bad-{name}"]
    assert r.rc == 2, (r.rc, r.err)
    lines = r.err.strip().splitlines()
    assert len(lines) == 1, r.err
    assert "Traceback" not in r.err + r.out
    assert BAD[name][2].lower() in lines[0].lower(), lines[0]
    assert r.out == ""


# ------------------------------------------------------------------ sim

def test_sim_run_directory_format(results, problem):
    """`dnpg sim` writes 5 metrics rows with the documented keys and a summary with 6 agents' 64-hex theta/W digests."""
    ok(results["sim-D1"])
    summary, rows = read_run(results["dirs"]["D1"])
    assert SUMMARY_KEYS <= set(summary)
    assert summary["rounds"] == 5 and summary["mode"] == "serial" and summary["agents"] == 6
    assert [r["round"] for r in rows] == list(range(5))
    for r in rows:
        assert ROW_KEYS <= set(r)
        assert np.isfinite([r["J"], r["consensus_error"], r["td_error"], r["wall_s"]]).all()
        assert -0.5 <= r["J"] <= 0
    # ||grad J|| is exact every train.grad_every rounds and always in the last row
    assert np.isfinite(rows[-1]["grad_norm"]) and rows[-1]["grad_norm"] > 0
    assert [r["wall_s"] for r in rows] == sorted(r["wall_s"] for r in rows)
    assert summary["J_final"] == rows[-1]["J"]
    assert summary["J_star"] == pytest.approx(-0.092222222222, abs=1e-9)
    gap = (summary["J_star"] - summary["J_final"]) / (summary["J_star"] - summary["J_initial"])
    assert summary["gap"] == pytest.approx(gap, rel=1e-12)
    # J_initial is the exact J of the shared init theta_i(0) = block i of W'(0)
    from dnpg.model.exact import ExactEvaluator
    p = problem("path-1-1")
    assert summary["J_initial"] == pytest.approx(ExactEvaluator(p.world, p.feature_name, p.init).J(p.init.W0),
                                                 abs=1e-12)
    dig = summary["digests"]
    assert sorted(dig) == [str(i) for i in range(1, 7)]
    for v in dig.values():
        assert set(v) == {"theta", "W"} and HEX64.match(v["theta"]) and HEX64.match(v["W"])
    assert len({v["theta"] for v in dig.values()}) == 6  # every agent has its own actor


def test_sim_is_deterministic_and_seeded(results):
    """Two sims with the same scenario and seed have identical digests and J curves; train.seed=1 gives different digests."""
    for k in ("sim-D1", "sim-D2", "sim-seed1"):
        ok(results[k])
    d = results["dirs"]
    (s1, r1), (s2, r2), (s3, _) = read_run(d["D1"]), read_run(d["D2"]), read_run(d["S1"])
    assert s1["digests"] == s2["digests"]
    assert [r["J"] for r in r1] == [r["J"] for r in r2]
    assert (s1["J_initial"], s1["J_final"]) == (s2["J_initial"], s2["J_final"])
    assert s3["seed"] == 1 and s1["seed"] == 0
    for i in s1["digests"]:
        assert s1["digests"][i]["theta"] != s3["digests"][i]["theta"]
        assert s1["digests"][i]["W"] != s3["digests"][i]["W"]


def test_sim_config_toml_reloads_to_the_same_scenario(results):
    """The run directory's config.toml reloads with load_scenario to a Scenario equal to the one the run used."""
    ok(results["sim-D1"])
    again = load_scenario(results["dirs"]["D1"] / "config.toml")
    assert again == load_scenario(S11, ["train.rounds=5"])
    assert again.train.rounds == 5 and again.name == "path-1-1"


# ------------------------------------------------------------------ baseline

def test_baseline_exact_gradient_ascent_is_monotone(results):
    """`dnpg baseline` (exact tabular softmax PG) starts at the uniform J and increases J strictly every iteration for 50 rounds."""
    ok(results["baseline"])
    summary, rows = read_run(results["dirs"]["B"])
    assert SUMMARY_KEYS <= set(summary) and summary["rounds"] == 50 and summary["mode"] == "baseline"
    assert [r["round"] for r in rows] == list(range(50))
    for r in rows:
        assert ROW_KEYS <= set(r)
    J = [summary["J_initial"]] + [r["J"] for r in rows]
    assert summary["J_initial"] == pytest.approx(-0.110364787237, abs=1e-9)  # zero logits = uniform policy
    assert (np.diff(J) > 0).all(), np.diff(J)
    assert summary["J_final"] == rows[-1]["J"] <= summary["J_star"] + 1e-12
    assert summary["J_star"] == pytest.approx(-0.092222222222, abs=1e-9)
    assert set(summary["digests"]) == {"central"} and HEX64.match(summary["digests"]["central"]["theta"])
