"""Deployment: docker-compose.yml validates (TLS, one secret and one volume per service), dnpg prepare writes a run
directory with its users (and with --tls their certificates), endpoints and open mode are checked."""
from __future__ import annotations

import json
import re
import shutil
import stat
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


ROLES = ["coordinator", "envserver", *[f"agent-{i}" for i in range(1, 7)]]


def _service(text: str, name: str) -> str:
    """The block of one service in docker-compose.yml (up to the next service or section)."""
    m = re.search(rf"^  {re.escape(name)}:\n((?:    .*\n|\s*\n)+)", text.split("\nservices:\n", 1)[1], re.M)
    assert m, name
    return m.group(1)


def test_compose_services_one_image_own_secret_own_volume_tls():
    text = (ROOT / "docker-compose.yml").read_text()
    assert text.count("image: ${DNPG_IMAGE:-dnpg:latest}") == 2  # the shared anchor and prepare
    router = _service(text, "router")
    for flag in ('"--listen", "tls/0.0.0.0:7447"', '"--dictionary", "/run/secrets/router.dictionary"',
                 '"--acl", "/run/secrets/router.acl.json"', '"--tls", "/run/secrets/router.tls.json"'):
        assert flag in router.replace("\n              ", " "), flag
    assert "secrets: [router.dictionary, router.acl.json, router.tls.json]" in router and "volumes" not in router
    for name in ROLES:
        block = _service(text, name)
        cmd = ["agent", "--id", name.split("-")[1]] if name.startswith("agent") else [name]
        assert "command: [" + ", ".join(f'"{c}"' for c in cmd) + ', "--connect", "tls/router:7447"' in block
        assert f'"--secret", "/run/secrets/{name}"' in block and f"secrets: [{name}]" in block  # its own only
        assert f"volumes: [{name}:/run/dnpg, *config, *run]" in block  # its own volume; the shared files read-only
    # secrets are files of the prepared directory, given one per service: no volume or bind holds them all
    assert re.findall(r"^\s+file: \$\{DNPG_RUN:-./deploy/run\}/secrets/(\S+)$", text, re.M) == \
        ["router.dictionary", "router.acl.json", "router.tls.json", *[f"{n}.secret" for n in ROLES]]
    assert not re.search(r"^\s+- .*secrets.*:/", text, re.M)
    docker = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", docker, re.M) and "FROM ${BASE_IMAGE}" in docker
    assert 'ARG TORCH_ARGS="--index-url https://download.pytorch.org/whl/cpu"' in docker and "torch==2.13.0" in docker
    assert "ARG PIP_ARGS=" in docker and '$PIP_ARGS "/src[envs]"' in docker  # with the PettingZoo extra


def test_prepare_writes_run_directory(tmp_path):
    out = tmp_path / "rd"
    p = dnpg("prepare", "scenarios/path-3-2-1.toml", "--out", str(out), "--router", "tcp/10.0.0.5:7447",
             "--set", "train.rounds=3", "--run", "run-test1")
    assert "run run-test1" in p.stdout and "copy to router host" in p.stdout
    info = json.loads((out / "run.json").read_text())
    assert info == {"run": "run-test1", "router": "tcp/10.0.0.5:7447", "scenario": "scenarios/path-3-2-1.toml"}
    assert "rounds = 3" in (out / "config.toml").read_text() and (out / "logs").is_dir()
    sdir = out / "secrets"  # the users dnpg run provisions, one file each, no TLS without --tls
    assert stat.S_IMODE(sdir.stat().st_mode) == 0o700
    names = sorted(f.name for f in sdir.iterdir())
    assert names == sorted([*[f"{u}.secret" for u in [*ROLES, "recorder", "cli"]], "router.dictionary",
                            "router.acl.json"])
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in sdir.iterdir())
    a1 = json.loads((sdir / "agent-1.secret").read_text())
    assert a1["user"] == "agent-1" and a1["run"] == "run-test1" and "tls" not in a1


def test_prepare_tls_one_certificate_per_user(tmp_path):
    out = tmp_path / "rd"
    dnpg("prepare", "scenarios/path-1-1.toml", "--out", str(out), "--router", "tls/router.example:7447", "--tls",
         "--tls-name", "10.0.0.5")
    from cryptography import x509
    from cryptography.x509.oid import NameOID
    sdir = out / "secrets"
    ca = None
    for f in sorted(sdir.glob("*.secret")):
        data = json.loads(f.read_text())
        cert = x509.load_pem_x509_certificate(data["tls"]["cert"].encode())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == data["user"] == f.stem
        ca = ca or data["tls"]["ca"]
        assert data["tls"]["ca"] == ca  # one CA per run
        cert.verify_directly_issued_by(x509.load_pem_x509_certificate(ca.encode()))
    router = json.loads((sdir / "router.tls.json").read_text())
    san = x509.load_pem_x509_certificate(router["cert"].encode()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert {"router.example", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
    assert {"10.0.0.5", "127.0.0.1"} <= {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    assert "PRIVATE KEY" not in router["ca"] and all("PRIVATE KEY" not in json.loads(f.read_text())["tls"]["ca"]
                                                     for f in sdir.glob("*.secret"))  # the CA's key is nowhere
    acl = json.loads((sdir / "router.acl.json").read_text())
    assert all(s["cert_common_names"] == s["usernames"] for s in acl["subjects"])


@pytest.mark.parametrize("args", [["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router", "router:7447"],
                                  ["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router",
                                   "tcp/h:7447", "--run", "a/b"],
                                  ["run", "scenarios/path-1-1.toml", "--out", "{tmp}/x", "--listen", "tcp/127.0.0.1:99999"],
                                  ["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router", "tcp/h:7447",
                                   "--tls"],
                                  ["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router", "tls/h:7447"],
                                  ["prepare", "scenarios/path-3-2-1.toml", "--out", "{tmp}/x", "--router", "tls/h:7447",
                                   "--tls", "--no-auth"],
                                  ["run", "scenarios/path-1-1.toml", "--out", "{tmp}/x", "--tls", "--no-auth"],
                                  ["run", "scenarios/path-1-1.toml", "--out", "{tmp}/x", "--tls", "--listen",
                                   "tcp/127.0.0.1:7447"],
                                  ["router", "--listen", "tcp/127.0.0.1:7447"],
                                  ["router", "--listen", "tcp/127.0.0.1:7447", "--dictionary", "{tmp}/d"],
                                  ["router", "--listen", "tls/127.0.0.1:7447", "--no-auth", "--tls", "{tmp}/t"]])
def test_bad_endpoints_one_line_exit_2(tmp_path, args):
    p = dnpg(*[a.format(tmp=tmp_path) for a in args], check=False, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
