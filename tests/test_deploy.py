"""Deployment: docker-compose.yml validates, dnpg prepare writes a run directory, endpoints are checked."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from tests.e2e import ROOT, dnpg

COMPOSE = shutil.which("docker-compose")


@pytest.mark.skipif(COMPOSE is None, reason="no docker-compose binary (Debian package docker-compose)")
def test_compose_file_validates():
    p = subprocess.run([COMPOSE, "config", "-q"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    services = subprocess.run([COMPOSE, "config", "--services"], cwd=ROOT, capture_output=True, text=True,
                              timeout=60).stdout.split()
    assert sorted(services) == sorted(["prepare", "router", "coordinator", "envserver",
                                       *[f"agent-{i}" for i in range(1, 7)]])


def test_compose_services_share_one_image_and_differ_in_command():
    text = (ROOT / "docker-compose.yml").read_text()
    assert text.count("image: dnpg:latest") == 2  # the shared anchor and prepare
    for i in range(1, 7):
        assert f'command: ["agent", "--id", "{i}", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]' in text
    docker = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim$", docker, re.M) and "torch==2.13.0" in docker
    assert "download.pytorch.org/whl/cpu" in docker


def test_prepare_writes_run_directory(tmp_path):
    out = tmp_path / "rd"
    p = dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(out), "--router", "tcp/10.0.0.5:7447",
             "--set", "train.rounds=3", "--run", "run-test1")
    assert "run run-test1" in p.stdout
    info = json.loads((out / "run.json").read_text())
    assert info == {"run": "run-test1", "router": "tcp/10.0.0.5:7447", "scenario": "scenarios/path-3-2-1.toml"}
    assert "rounds = 3" in (out / "config.toml").read_text() and (out / "logs").is_dir()


@pytest.mark.parametrize("args", [["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router", "router:7447"],
                                  ["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router",
                                   "tcp/h:7447", "--run", "a/b"],
                                  ["run", "scenarios/path-1-1.toml", "--out", "{tmp}/x", "--listen", "tcp/127.0.0.1:99999"]])
def test_bad_endpoints_one_line_exit_2(tmp_path, args):
    p = dnpg(*[a.format(tmp=tmp_path) for a in args], check=False, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
