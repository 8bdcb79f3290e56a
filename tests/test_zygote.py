"""dnpg run's children forked from the warm template (dnpg.run.zygote), and DNPG_FORK=0 (one fresh interpreter per
child): both equal dnpg sim bit for bit; forked children are named after their role; the template never imports
Zenoh."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.e2e import DNPG, ROOT, dnpg, kill_all, wait_for

pytestmark = pytest.mark.e2e
ROUNDS = 40  # a whole run (a stopped run anneals its exploration over the rounds it was started with)
SET = ["--set", f"train.rounds={ROUNDS}", "--set", "critic.T_c=10", "--quiet"]


def _live_run(run_dir, env: dict) -> tuple[dict[str, str], dict]:
    """Start dnpg run, read every child's /proc comm while it runs, wait for its end; (role-id -> comm, summary)."""
    proc = subprocess.Popen([*DNPG, "run", "scenarios/path-1-1.toml", "--out", str(run_dir), *SET], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
    try:
        wait_for(lambda: (run_dir / "metrics.jsonl").exists() and (run_dir / "metrics.jsonl").stat().st_size > 0,
                 120, "a first round")
        procs = json.loads((run_dir / "processes.json").read_text())
        comm = {}
        for p in procs:
            with open(f"/proc/{p['pid']}/comm") as f:
                comm[f"{p['role']}-{p['id']}"] = f.read().strip()
        proc.wait(300)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        kill_all(run_dir, proc)
    return comm, json.loads((run_dir / "summary.json").read_text())


@pytest.mark.parametrize("fork", ["1", "0"])
def test_forked_and_fresh_children_equal_sim(tmp_path, fork):
    comm, run_s = _live_run(tmp_path / "run", {"DNPG_FORK": fork})
    sim_dir = tmp_path / "sim"
    dnpg("sim", "scenarios/path-1-1.toml", "--out", str(sim_dir), *SET)
    assert run_s["rounds"] == ROUNDS
    assert run_s["digests"] == json.loads((sim_dir / "summary.json").read_text())["digests"]
    if fork == "1":  # forked from the template: named after their role (the command line is the launcher's)
        assert all(comm[k] == f"dnpg {k}"[:15] for k in comm if not k.startswith("router"))  # comm: 15 bytes
        assert comm["router-0"] != "dnpg router-0"  # the router is started with subprocess
    else:
        assert not any(c.startswith("dnpg ") for c in comm.values())


def test_the_template_refuses_to_fork_after_zenoh(tmp_path):
    code = ("import zenoh; from dnpg.run import zygote\n"
            "try:\n    zygote.fork_role('agent', [], __import__('pathlib').Path(r'%s'), {})\n"
            "except RuntimeError as e:\n    print('refused:', e)\n" % (tmp_path / "x.log"))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "refused: dnpg run imported zenoh" in out.stdout, out.stderr
