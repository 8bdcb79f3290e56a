"""Several hosts: router endpoints and ``dnpg prepare`` (the run directory without starting anything).

    dnpg prepare SCENARIO --out DIR --router tcp/HOST:PORT [--set k=v ...] [--run RUN_ID]

writes DIR/config.toml (the resolved scenario) and DIR/run.json (run id, router endpoint) exactly
as ``dnpg run`` does, so that the processes can be started by hand, by a container runtime or on
other hosts (copy config.toml and run.json there)::

    dnpg router --listen tcp/0.0.0.0:7447
    dnpg coordinator --connect tcp/ROUTER:7447 --run-dir DIR
    dnpg envserver   --connect tcp/ROUTER:7447 --run-dir DIR
    dnpg agent --id I --connect tcp/ROUTER:7447 --run-dir DIR      # I = 1..N, any host

Start order does not matter: clients retry connecting to the router for 10 s, and the coordinator
starts round 0 only once every agent's and the envserver's liveliness token is up
(``runtime.start_timeout_s``). The coordinator writes metrics.jsonl and summary.json into its DIR.
"""
from __future__ import annotations

import re
import uuid
from pathlib import Path
from typing import List, Optional

import typer

from dnpg.errors import UserError

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def parse_endpoint(text: str) -> tuple[str, str, int]:
    """``tcp/10.0.0.1:7447`` -> ("tcp", "10.0.0.1", 7447); anything else is a one-line UserError."""
    m = _ENDPOINT.match(text.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise UserError(f"endpoint {text!r}: expected PROTO/HOST:PORT, e.g. tcp/0.0.0.0:7447")
    return m.group(1), m.group(2), int(m.group(3))


def local_connect(listen: str) -> str:
    """The endpoint a process on the router's own host connects to (a wildcard listen -> loopback)."""
    proto, host, port = parse_endpoint(listen)
    if host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
    return f"{proto}/{host}:{port}"


def prepare(scenario: Path, out: Path, router: str, overrides: list[str], run: str | None = None) -> dict:
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    from dnpg.store.rundir import RunDir
    parse_endpoint(router)
    if run is not None and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", run):
        raise UserError(f"--run {run!r}: letters, digits, '-' and '_' only")
    problem = Problem(load_scenario(scenario, overrides))
    _ = problem.d, problem.schedule
    rd = RunDir(out).create(problem.scenario)
    (rd.path / "summary.json").unlink(missing_ok=True)
    info = {"run": run or f"run-{uuid.uuid4().hex[:8]}", "router": router, "scenario": str(scenario)}
    rd.write_json("run.json", info)
    return {**info, "agents": problem.n}


def register(app: typer.Typer) -> None:
    @app.command("prepare")
    def prepare_cmd(scenario: Path, out: Path = typer.Option(..., "--out", help="run directory to write"),
                    router: str = typer.Option(..., "--router", help="the router endpoint clients connect to"),
                    set_: Optional[List[str]] = typer.Option(None, "--set", help="override: section.key=value"),
                    run: Optional[str] = typer.Option(None, "--run", help="run id (default: random)")):
        """Write a run directory (config.toml, run.json) for processes started elsewhere (hosts, containers)."""
        info = prepare(scenario, out, router, set_ or [], run)
        typer.echo(f"prepared {out}: run {info['run']}, {info['agents']} agents, router {router}")
