"""docker-compose up of the 3-2-1 run: 10 containers, TLS with auth + ACL, 100 rounds.

* a clean run: its summary.json digests equal ``dnpg sim``'s on the same config.toml;
* a run in which agent-3's container is ``docker kill``-ed mid-run and ``docker start``-ed again: it
  resumes from its checkpoint (its own volume), and metrics.jsonl records rounds 0..99 each exactly once;
* ``docker-compose down -v`` leaves no container, network or volume of the project (by its label).

The run directory is prepared on the host (``dnpg prepare --tls``); each container gets only its own
secret (compose secrets) and its own volume. Needs a Docker engine and the image (``make image``):
skipped, with the reason, where either is missing (e.g. DOCKER_HOST pointing nowhere). Every container,
network and volume of the test's project is removed by id in a finally.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tarfile
import time
import uuid
from pathlib import Path

import pytest

from tests.e2e import ROOT, dnpg, wait_for

pytestmark = [pytest.mark.docker, pytest.mark.e2e]
IMAGE = os.environ.get("DNPG_IMAGE", "dnpg:latest")
ROUNDS = 100
LABEL = "com.docker.compose.project"


def _run(*cmd: str, timeout: float = 120, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    p = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                       env=None if env is None else {**os.environ, **env})
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def docker_missing() -> str | None:
    """Why the compose test cannot run here, or None."""
    for tool in ("docker", "docker-compose"):
        if shutil.which(tool) is None:
            return f"no {tool} command"
    try:
        p = _run("docker", "info", "--format", "{{.ServerVersion}}", timeout=30, check=False)
    except subprocess.TimeoutExpired:
        return f"no Docker engine answers within 30 s (DOCKER_HOST={os.environ.get('DOCKER_HOST', 'default')})"
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["no answer"])[-1]
        return f"no Docker engine answers ({last})"
    if _run("docker", "image", "inspect", IMAGE, check=False).returncode != 0:
        return f"no image {IMAGE} (build it with `make image`, or `docker build -t {IMAGE} .` with a registry)"
    return None


@pytest.fixture(scope="module")
def docker():
    reason = docker_missing()
    if reason:
        pytest.skip(reason)


class Project:
    """One compose project (its own name) of the shipped docker-compose.yml on a prepared run directory."""

    def __init__(self, run_dir: Path) -> None:
        self.name = f"dnpgtest{uuid.uuid4().hex[:8]}"
        self.env = {"DNPG_RUN": str(run_dir), "DNPG_IMAGE": IMAGE}
        self.log = ""

    def compose(self, *args: str, timeout: float = 180, check: bool = True) -> subprocess.CompletedProcess:
        return _run("docker-compose", "-p", self.name, "-f", str(ROOT / "docker-compose.yml"), *args,
                    timeout=timeout, check=check, env=self.env)

    def ids(self, kind: str, service: str | None = None) -> list[str]:
        flt = ["--filter", f"label={LABEL}={self.name}"]
        if service:
            flt += ["--filter", f"label=com.docker.compose.service={service}"]
        cmd = {"container": ["docker", "ps", "-a", "-q"], "network": ["docker", "network", "ls", "-q"],
               "volume": ["docker", "volume", "ls", "-q"]}[kind]
        return _run(*cmd, *flt).stdout.split()

    def container(self, service: str) -> str:
        found = self.ids("container", service)
        assert len(found) == 1, (service, found)
        return found[0]

    def state(self, service: str) -> tuple[str, int]:
        out = _run("docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", self.container(service)).stdout
        status, code = out.split()
        return status, int(code)

    def read(self, service: str, path: str) -> str | None:
        """A file of a container (running or exited), or None while it does not exist."""
        p = subprocess.run(["docker", "cp", f"{self.container(service)}:{path}", "-"], capture_output=True, timeout=60)
        if p.returncode != 0:
            return None
        with tarfile.open(fileobj=io.BytesIO(p.stdout)) as tar:
            member = tar.getmembers()[0]
            return tar.extractfile(member).read().decode()

    def status(self) -> dict:
        text = self.read("coordinator", "/run/dnpg/status.json")
        try:
            return json.loads(text) if text else {}
        except ValueError:  # written atomically, but be safe
            return {}

    def finished(self) -> bool:
        status, code = self.state("coordinator")
        assert status != "exited" or code == 0, f"the coordinator exited with {code}\n{self.logs()}"
        return status == "exited"

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "40", check=False).stdout

    def remove_everything(self) -> None:
        """By id: whatever `down -v` did not remove (or all of it, when the test failed before)."""
        for cid in self.ids("container"):
            _run("docker", "rm", "-f", "-v", cid, check=False)
        for nid in self.ids("network"):
            _run("docker", "network", "rm", nid, check=False)
        for vid in self.ids("volume"):
            _run("docker", "volume", "rm", "-f", vid, check=False)


def prepare(tmp: Path) -> Path:
    run_dir = tmp / "run"
    dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router", "tls/router:7447", "--tls",
         "--set", f"train.rounds={ROUNDS}")
    return run_dir


def metrics_rounds(text: str) -> list[int]:
    return [json.loads(line)["round"] for line in text.splitlines() if line.strip()]


def down_leaves_nothing(p: Project) -> None:
    p.compose("down", "-v", "--remove-orphans", timeout=180)
    left = {k: p.ids(k) for k in ("container", "network", "volume")}
    assert left == {"container": [], "network": [], "volume": []}, left


def test_compose_tls_run_equals_sim(docker, tmp_path):
    run_dir = prepare(tmp_path)
    sim = tmp_path / "sim"
    dnpg("sim", str(run_dir / "config.toml"), "--out", str(sim), "--quiet")
    p = Project(run_dir)
    try:
        p.compose("up", "-d")
        assert len(p.ids("container")) == 9  # router, coordinator, envserver, 6 agents (prepare: a profile)
        wait_for(p.finished, 600, "the coordinator to finish 100 rounds", interval=1.0)
        summary = json.loads(p.read("coordinator", "/run/dnpg/summary.json"))
        rounds = metrics_rounds(p.read("coordinator", "/run/dnpg/metrics.jsonl"))
        p.log = p.logs()
        states = {s: p.state(s) for s in ["envserver", *[f"agent-{i}" for i in range(1, 7)]]}
        assert summary["rounds"] == ROUNDS and rounds == list(range(ROUNDS))
        assert summary["digests"] == json.loads((sim / "summary.json").read_text())["digests"]
        assert all(st == ("exited", 0) for st in states.values()), states
        assert p.state("router")[0] == "running"
        assert "tls/0.0.0.0:7447" in " ".join(json.loads(_run("docker", "inspect", "-f", "{{json .Args}}",
                                                              p.container("router")).stdout))
        down_leaves_nothing(p)
    finally:
        print(p.log)
        p.remove_everything()


def test_compose_agent_killed_and_started_rejoins(docker, tmp_path):
    run_dir = prepare(tmp_path)
    p = Project(run_dir)
    try:
        p.compose("up", "-d")
        wait_for(lambda: p.status().get("round", -1) >= 25, 300, "round 25", interval=0.5)
        agent3 = p.container("agent-3")
        _run("docker", "kill", agent3)
        killed_at = p.status()["round"]
        wait_for(lambda: 3 not in p.status().get("alive", [3]), 60, "the coordinator to drop agent 3", interval=0.3)
        wait_for(lambda: p.status().get("round", -1) >= killed_at + 5, 120, "5 rounds without agent 3", interval=0.3)
        assert p.state("agent-3")[0] == "exited"  # docker kill is a manual stop: no restart policy brought it back
        _run("docker", "start", agent3)
        wait_for(p.finished, 600, "the coordinator to finish 100 rounds", interval=1.0)
        rows = [json.loads(line) for line in p.read("coordinator", "/run/dnpg/metrics.jsonl").splitlines() if line]
        summary = json.loads(p.read("coordinator", "/run/dnpg/summary.json"))
        agent_log = _run("docker", "logs", agent3).stderr
        p.log = p.logs()
        assert [r["round"] for r in rows] == list(range(ROUNDS))  # every round recorded exactly once
        without = [r["round"] for r in rows if 3 not in r["live"]]
        assert without and min(without) >= killed_at - 1, (without, killed_at)
        assert 3 in rows[-1]["live"] and p.state("agent-3") == ("exited", 0)
        resumed = [r for r in rows if "3" in (r.get("resumed") or {})]
        assert resumed and resumed[0]["round"] > max(without)
        assert "resumed from checkpoint of round" in agent_log, agent_log[-2000:]
        seen = {e["event"] for e in summary["faults"] if 3 in e.get("agents", [])}
        assert {"dead", "rejoins", "resumed"} <= seen, summary["faults"]
        assert summary["rounds"] == ROUNDS
        down_leaves_nothing(p)
    finally:
        print(p.log)
        p.remove_everything()
