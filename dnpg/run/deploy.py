"""Several hosts: router endpoints and ``dnpg prepare`` (the run directory without starting anything).

    dnpg prepare SCENARIO --out DIR --router tls/HOST:PORT --tls [--tls-name NAME ...] [--set k=v ...] [--run ID]

writes DIR/config.toml (the resolved scenario), DIR/run.json (run id, router endpoint) and DIR/secrets/
(one user and password per process, the router's dictionary and ACL; with ``--tls`` a per-run CA, each
process's certificate inside its own secret file and the router's in router.tls.json) exactly as
``dnpg run`` does, so that the processes can be started by hand, by a container runtime or on other
hosts. Every host gets config.toml and run.json; the router host the three router files; every other
host only its own secret file (docs/deployment.md)::

    dnpg router --listen tls/0.0.0.0:7447 --dictionary router.dictionary --acl router.acl.json --tls router.tls.json
    dnpg coordinator --connect tls/ROUTER:7447 --run-dir DIR --secret coordinator.secret
    dnpg envserver   --connect tls/ROUTER:7447 --run-dir DIR --secret envserver.secret
    dnpg agent --id I --connect tls/ROUTER:7447 --run-dir DIR --secret agent-I.secret   # I = 1..N, any host

Start order does not matter: clients retry connecting to the router for 10 s, and the coordinator
starts round 0 only once every agent's and the envserver's liveliness token is up
(``runtime.start_timeout_s``). The coordinator writes metrics.jsonl and summary.json into its DIR.
``--no-auth`` (no secrets; ``dnpg router --no-auth``) is the explicit open mode.
"""
from __future__ import annotations

import re
import uuid
from pathlib import Path
from typing import List, Optional

import typer

from dnpg.errors import UserError

from dnpg.net.endpoints import local_connect, parse_endpoint  # noqa: F401  (also imported from here)


def prepare(scenario: Path, out: Path, router: str, overrides: list[str], run: str | None = None,
            auth: bool = True, tls: bool = False, names: list[str] | None = None) -> dict:
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    from dnpg.net.security import provision
    from dnpg.net.tls import check_endpoints, router_names
    from dnpg.store.rundir import RunDir
    parse_endpoint(router)
    if tls and not auth:
        raise UserError("--tls needs the run's users and their certificates: not with --no-auth")
    check_endpoints([router], tls, "--router")
    if run is not None and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", run):
        raise UserError(f"--run {run!r}: letters, digits, '-' and '_' only")
    for name in names or []:
        if not re.fullmatch(r"[A-Za-z0-9_.:-]{1,253}", name):
            raise UserError(f"--tls-name {name!r}: a host name or an IP address")
    from dnpg.envs.probe import resolve
    problem = Problem(resolve(load_scenario(scenario, overrides)))  # a PettingZoo env's spec: into config.toml
    _ = problem.d, problem.schedule
    rd = RunDir(out).create(problem.scenario)
    for stale in ("summary.json", "status.json", "metrics.jsonl", "decisions.jsonl"):
        (rd.path / stale).unlink(missing_ok=True)
    info = {"run": run or f"run-{uuid.uuid4().hex[:8]}", "router": router, "scenario": str(scenario)}
    rd.write_json("run.json", info)
    # the same users, passwords, ACL (and with --tls CA + certificates) as dnpg run provisions
    sec = provision(rd.path, problem, info["run"], tls_names=router_names([router], names) if tls else None) \
        if auth else None
    return {**info, "agents": problem.n, "secrets": sec}


def copy_plan(out: Path, sec, n: int) -> list[str]:
    """What each host needs from the prepared directory (printed by ``dnpg prepare``)."""
    if sec is None:
        return [f"every host: {out}/config.toml, {out}/run.json (open router: dnpg router --no-auth)"]
    s = f"{out}/secrets"
    router = f"{s}/router.dictionary, {s}/router.acl.json" + (f", {s}/router.tls.json" if sec.tls else "")
    return [f"every host: {out}/config.toml, {out}/run.json",
            f"router host: {router}",
            f"coordinator / envserver / agent I host: only its own {s}/coordinator.secret, envserver.secret, "
            f"agent-I.secret (I = 1..{n}); recorder.secret only where a recorder runs; "
            f"cli.secret nowhere (dnpg isolate / heal / stop act on a dnpg run directory only)"]


def register(app: typer.Typer) -> None:
    @app.command("prepare")
    def prepare_cmd(scenario: Path, out: Path = typer.Option(..., "--out", help="run directory to write"),
                    router: str = typer.Option(..., "--router", help="the router endpoint clients connect to"),
                    set_: Optional[List[str]] = typer.Option(None, "--set", help="override: section.key=value"),
                    run: Optional[str] = typer.Option(None, "--run", help="run id (default: random)"),
                    tls: bool = typer.Option(False, "--tls", help="a per-run CA and a certificate per process "
                                             "(--router tls/HOST:PORT)"),
                    tls_name: Optional[List[str]] = typer.Option(None, "--tls-name", help="a further name or "
                                                                 "address the router's certificate is valid for"),
                    no_auth: bool = typer.Option(False, "--no-auth", help="no credentials: an open router")):
        """Write a run directory (config.toml, run.json, secrets/) for processes started elsewhere (hosts, containers)."""
        info = prepare(scenario, out, router, set_ or [], run, auth=not no_auth, tls=tls, names=tls_name or [])
        typer.echo(f"prepared {out}: run {info['run']}, {info['agents']} agents, router {router}"
                   + (", TLS" if tls else "") + ("" if info["secrets"] else ", no authentication"))
        for line in copy_plan(out, info["secrets"], info["agents"]):
            typer.echo(f"  copy to {line}")
