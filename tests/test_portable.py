"""The same bits on every x86-64 CPU path: the golden digests with torch, numpy and numba each forced onto their
lowest and their other instruction sets (ATEN_CPU_CAPABILITY, NPY_DISABLE_CPU_FEATURES, NUMBA_CPU_NAME), and one
dnpg run whose processes compute on different paths, against dnpg sim. docs/numerics.md says why it holds."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e import ROOT, alive, dnpg, metrics_rows, wait_for

GOLDEN = ROOT / "tests" / "golden"
DRIVER = r"""
import json, sys, tempfile
from pathlib import Path
import numba, torch
from numpy._core._multiarray_umath import __cpu_features__ as npy
from dnpg.model.config import load_scenario
from dnpg.model.probe import fingerprint
from dnpg.model.problem import Problem
from dnpg.run.serial import run_serial
out = {"_path": {"torch": torch.backends.cpu.get_cpu_capability(), "numba": numba.config.CPU_NAME or "host",
                 "numpy": [k for k in ("X86_V3", "X86_V4") if npy.get(k)]},  # numpy's dispatch targets in use
       "_numerics": fingerprint()}
for f in sorted(Path(sys.argv[1]).glob("*.toml")):
    with tempfile.TemporaryDirectory() as td:
        s = run_serial(Problem(load_scenario(f)), td, progress=False)
        rows = [json.loads(line) for line in (Path(td) / "metrics.jsonl").read_text().splitlines()]
        out[f.stem] = {"digests": s["digests"], "J": [r["J"] for r in rows], "J_final": s["J_final"]}
print(json.dumps(out))
"""


def _cpu_flags() -> set[str]:
    try:
        line = next(ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags"))
    except (OSError, StopIteration):
        return set()
    return set(line.split(":", 1)[1].split())


LOWEST = {"ATEN_CPU_CAPABILITY": "default", "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
          "NUMBA_CPU_NAME": "generic"}


IR_CHECK = r"""
import json, re
from dnpg.kernels.warm import warm
from dnpg.kernels import actor, critic, exact, mathlib
warm()
out = {}
for mod in (mathlib, critic, actor, exact):
    for name in dir(mod):
        f = getattr(mod, name)
        if hasattr(f, "py_func") and not getattr(f, "_can_compile", True) and f.py_func.__module__ == mod.__name__:
            ir = "".join(f.inspect_llvm().values())
            asm = "".join(f.inspect_asm().values())
            out[name] = {"flags": sorted(set(re.findall(r"\bf(?:add|sub|mul|div) (fast|contract|reassoc|afn|arcp)\b", ir))),
                         "fma": bool(re.search(r"llvm\.fma|fmuladd", ir)) or "vfmadd" in asm, "ymm": "ymm" in asm}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def generic_cache(tmp_path_factory):
    """A numba cache for the generic x86-64 target, filled once (every kernel compiled afresh without AVX or FMA),
    and what that compilation shows: no fast-math flag on any float operation, no FMA, no AVX register."""
    d = tmp_path_factory.mktemp("numba-generic")
    env = {**os.environ, **LOWEST, "NUMBA_CACHE_DIR": str(d)}
    p = subprocess.run([sys.executable, "-c", IR_CHECK], cwd=ROOT, env=env, timeout=900, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    return d, json.loads(p.stdout)


def test_the_kernels_allow_no_reassociation_and_no_fma(generic_cache):
    """Every kernel's LLVM IR has no fast-math flag (fast, contract, reassoc, ...) and no fused multiply-add: the
    fixed operation order is what LLVM emits on every target (docs/numerics.md)."""
    _, ir = generic_cache
    assert len(ir) >= 15
    assert all(not v["flags"] and not v["fma"] and not v["ymm"] for v in ir.values()), ir


def _variants(generic_cache: Path) -> dict[str, dict[str, str]]:
    flags = _cpu_flags()
    out = {"lowest": {**LOWEST, "NUMBA_CACHE_DIR": str(generic_cache[0])}}
    if "avx2" in flags:
        out["avx2"] = {"ATEN_CPU_CAPABILITY": "avx2"}
    if "avx512f" in flags:
        out["avx512"] = {"ATEN_CPU_CAPABILITY": "avx512"}
    return out


def test_golden_digests_on_every_cpu_path(generic_cache):
    """The four golden configurations give tests/golden/digests.json's digests and J bit for bit with torch,
    numpy and numba on their lowest instruction sets (no AVX, no FMA), on AVX2 and, where the CPU has it, on
    AVX-512; the numerics fingerprint agrees too."""
    want = json.loads((GOLDEN / "digests.json").read_text())
    got = {}
    for name, env in _variants(generic_cache).items():
        p = subprocess.run([sys.executable, "-c", DRIVER, str(GOLDEN)], cwd=ROOT, env={**os.environ, **env},
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        got[name] = json.loads(p.stdout)
        path = got[name].pop("_path")
        if name == "lowest":  # the variables took effect
            assert path == {"torch": "DEFAULT", "numba": "generic", "numpy": []}, path
        else:
            assert path["torch"] == name.upper(), path
        for config, expected in want.items():
            assert got[name][config] == expected, (name, config)
    assert len({g["_numerics"] for g in got.values()}) == 1 and len(got) >= 2


FOREIGN = ("import sys, dnpg.model.probe as probe; probe.fingerprint = lambda: '0123456789abcdef'; "
           "sys.argv = ['dnpg', *sys.argv[1:]]; from dnpg.cli import main; sys.exit(main())")  # another host's numerics


def _start(run_dir: Path, role: list[str], env: dict, log: str, foreign: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, "-c", FOREIGN, *role] if foreign else [sys.executable, "-m", "dnpg.cli", *role]
    with open(run_dir / "logs" / log, "ab") as f:
        return subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env={**os.environ, **env},
                                start_new_session=True)


def _run_by_hand(run_dir: Path, sets: list[str], env_of, foreign=()) -> dict[str, subprocess.Popen]:
    """dnpg prepare, then the router and every role as its own command (as on separate hosts), each with the
    environment ``env_of(name)``; the agents in ``foreign`` with another fingerprint. Returns the processes."""
    from dnpg.net.local import free_port
    port = free_port()
    dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router", f"tcp/127.0.0.1:{port}", *sets)
    sdir, logs = run_dir / "secrets", run_dir / "logs"
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir)]
    procs = {"router": _start(run_dir, ["router", "--listen", f"tcp/127.0.0.1:{port}", "--dictionary",
                                        str(sdir / "router.dictionary"), "--acl", str(sdir / "router.acl.json"),
                                        "--ready-file", str(logs / "router.ready")], {}, "router-0.log")}
    try:
        wait_for(lambda: (logs / "router.ready").exists() or procs["router"].poll() is not None, 60, "the router")
        for i in range(1, 7):
            procs[f"agent-{i}"] = _start(run_dir, ["agent", "--id", str(i), *common, "--secret",
                                                   str(sdir / f"agent-{i}.secret")], env_of(f"agent-{i}"),
                                         f"agent-{i}.log", foreign=i in foreign)
        for role in ("envserver", "coordinator"):
            procs[role] = _start(run_dir, [role, *common, "--secret", str(sdir / f"{role}.secret")], env_of(role),
                                 f"{role}-0.log")
    except BaseException:
        _kill(procs)
        raise
    return procs


def _kill(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait(10)


@pytest.mark.e2e
def test_a_run_whose_processes_compute_on_different_cpu_paths_equals_sim(tmp_path, generic_cache):
    """Agents 1, 3, 5 and the envserver on the lowest path (generic x86-64, torch's and numpy's baseline kernels),
    agents 2, 4, 6 and the coordinator on this CPU's own: one dnpg run, the digests of dnpg sim."""
    run_dir, sim_dir = tmp_path / "run", tmp_path / "sim"
    sets = ["--set", "train.rounds=4", "--set", "critic.T_c=12"]
    low = {**LOWEST, "NUMBA_CACHE_DIR": str(generic_cache[0])}
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs = _run_by_hand(run_dir, sets, lambda name: low if name in ("agent-1", "agent-3", "agent-5",
                                                                         "envserver") else {})
        coord = procs["coordinator"]
        wait_for(lambda: coord.poll() is not None, 300, "the coordinator to finish")
        assert coord.returncode == 0, (run_dir / "logs" / "coordinator-0.log").read_text()[-2000:]
        wait_for(lambda: all(p.poll() is not None for k, p in procs.items() if k != "router"), 60, "every process")
    finally:
        _kill(procs)
    assert not any(alive(p.pid) for p in procs.values())
    dnpg("sim", "scenarios/path-3-2-1.toml", "--out", str(sim_dir), *sets, "--quiet")
    run_s, sim_s = (json.loads((d / "summary.json").read_text()) for d in (run_dir, sim_dir))
    assert run_s["digests"] == sim_s["digests"] and run_s["J_final"] == sim_s["J_final"] and metrics_rows(run_dir) == 4


@pytest.mark.e2e
def test_a_process_that_would_compute_other_bits_is_refused(tmp_path):
    """An agent whose numerics fingerprint differs (another host's libraries, here simulated) stops the run in its
    first round: the coordinator exits 5 with one line naming agent 3 (also in status.json), every other process
    stops (the coordinator's Stop), no summary is written."""
    run_dir = tmp_path / "run"
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs = _run_by_hand(run_dir, ["--set", "train.rounds=4", "--set", "critic.T_c=8"], lambda name: {},
                             foreign=(3,))
        wait_for(lambda: all(p.poll() is not None for k, p in procs.items() if k != "router"), 300,
                 "every process to stop")
    finally:
        _kill(procs)
    assert procs["coordinator"].returncode == 5
    log = (run_dir / "logs" / "coordinator-0.log").read_text()
    assert "agent 3 computes other bits than the coordinator (numerics fingerprint 0123456789abcdef" in log
    status = json.loads((run_dir / "status.json").read_text())
    assert "agent 3" in status["refused"] and not (run_dir / "summary.json").exists()
    assert all(p.returncode == 0 for k, p in procs.items() if k not in ("router", "coordinator"))
