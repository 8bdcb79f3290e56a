"""Live control of a running ``dnpg run``: kill, restart, isolate, heal, status.

* ``dnpg kill RUN_DIR WHO``     SIGKILL of that OS process (PID from processes.json)
* ``dnpg restart RUN_DIR WHO``  ask the supervising ``dnpg run`` to start it again (it resumes
  from its checkpoint and rejoins at the next round boundary)
* ``dnpg isolate RUN_DIR AGENT... [--rounds A:B]`` / ``dnpg heal RUN_DIR AGENT...``  a Control
  message to the coordinator over Zenoh, applied at the next round boundary, acknowledged
* ``dnpg stop RUN_DIR``    finish early: the current round is the last one trained
* ``dnpg status RUN_DIR``  live / dead / isolated per agent, current round, last J, stalls

WHO is an agent id (``3`` or ``agent-3``) or ``router``, ``coordinator``, ``envserver``. Bad input
(an unknown id, a directory that is not a run, an empty round range) is one line, exit code 2.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import List, Optional

import psutil
import typer

from dnpg.errors import UserError
from dnpg.store.atomic import atomic_write

ROLES = ("router", "coordinator", "envserver", "recorder")


def _pid_alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _is_dnpg(pid: int) -> bool:
    try:
        return any("dnpg" in arg for arg in psutil.Process(pid).cmdline())
    except psutil.Error:
        return False


class RunHandle:
    """A run directory made by ``dnpg run``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        for name in ("run.json", "config.toml", "processes.json"):
            if not (self.path / name).is_file():
                raise UserError(f"{self.path}: not a run directory of dnpg run (no {name})")
        try:
            self.info = json.loads((self.path / "run.json").read_text())
            self.procs = json.loads((self.path / "processes.json").read_text())
        except ValueError:
            raise UserError(f"{self.path}: run.json or processes.json is not valid JSON") from None
        from dnpg.model.config import load_scenario
        self.n = load_scenario(self.path / "config.toml").n_agents

    def who(self, text: str) -> str:
        t = text.strip().lower()
        if t in ROLES:
            return t
        num = t.removeprefix("agent-").removeprefix("agent")
        if not num.isdigit():
            raise UserError(f"unknown process {text!r} (an agent id 1..{self.n}, router, coordinator or envserver)")
        return f"agent-{self.agent(num)}"

    def agent(self, text: str | int) -> int:
        try:
            i = int(text)
        except ValueError:
            raise UserError(f"unknown agent id {text!r} (agents are 1..{self.n})") from None
        if not 1 <= i <= self.n:
            raise UserError(f"unknown agent id {i} (agents are 1..{self.n})")
        return i

    def current(self, key: str) -> dict | None:
        found = [p for p in self.procs if (p["role"] if p["role"] in ROLES else f"agent-{p['id']}") == key]
        cur = [p for p in found if p.get("current", True)]
        return (cur or found or [None])[-1]

    def status(self) -> dict:
        try:
            return json.loads((self.path / "status.json").read_text())
        except (OSError, ValueError):
            return {}

    def supervised(self) -> bool:
        pid = self.info.get("launcher_pid")
        return bool(pid) and _pid_alive(int(pid))


def parse_rounds(text: str | None) -> tuple[int | None, int | None]:
    """``A:B`` -> rounds A..B-1 (half-open, like a Python slice); ``A:`` until healed; ``:B`` from the next round."""
    if text is None:
        return None, None
    if ":" not in text:
        raise UserError(f"--rounds {text!r}: expected A:B (rounds A..B-1)")
    a, b = (x.strip() for x in text.split(":", 1))
    try:
        first, last = (int(a) if a else None), (int(b) if b else None)
    except ValueError:
        raise UserError(f"--rounds {text!r}: A and B must be whole numbers") from None
    if (first is not None and first < 0) or (last is not None and last < 0):
        raise UserError(f"--rounds {text!r}: rounds are >= 0")
    if first is not None and last is not None and last <= first:
        raise UserError(f"--rounds {text!r}: the round range is empty")
    return first, last


def send_control(h: RunHandle, action: str, agents: list[int], first: int | None, last: int | None,
                 timeout: float = 10.0) -> dict:
    """Publish a Control request to the coordinator and wait for its Ack."""
    from dnpg.wire import protocol as pr
    from dnpg.wire import routes
    from dnpg.net.transport import Shell, client_config
    keys, req = routes.Keys(h.info["run"]), uuid.uuid4().hex[:16]
    got: dict = {}
    done = threading.Event()

    def on_ack(sample) -> None:
        try:
            msg = pr.decode(sample.payload.to_bytes())
        except pr.ProtocolError:
            return
        if isinstance(msg, pr.Ack) and msg.request == req:
            got.update(ok=msg.ok, detail=msg.detail, first=msg.first)
            done.set()

    from dnpg.net.security import client_auth
    secret = h.path / "secrets" / "cli.secret"
    auth = client_auth(secret) if secret.exists() else {}  # the run's cli credentials (dnpg run --no-auth: none)
    try:
        shell = Shell(client_config([h.info.get("connect", h.info["router"])], open_timeout_ms=3000, **auth),
                      handle_signals=False)
    except Exception:
        raise UserError(f"cannot reach the run's router at {h.info['router']} (is the run still going?)") from None
    try:
        shell.subscribe(keys.ack, on_ack)
        msg = pr.Control(run=keys.run, sender="cli", round=0, action=action, agents=agents, first=first, last=last,
                         request=req)
        deadline = time.monotonic() + timeout
        while not done.is_set() and time.monotonic() < deadline:  # re-sent until acknowledged (the coordinator dedupes)
            shell.put(keys.request, pr.encode(msg))
            done.wait(0.5)
    finally:
        shell.close()
    if not done.is_set():
        raise UserError(f"no answer from the coordinator within {timeout:.0f} s (is the run still going?)")
    return got


def kill_process(h: RunHandle, who: str) -> str:
    """SIGKILL one process of the run (its PID from processes.json); the answer ``dnpg kill`` prints."""
    h.procs = json.loads((h.path / "processes.json").read_text())  # a restart may have changed the PIDs
    key = h.who(who)
    p = h.current(key)
    if p is None or not _pid_alive(p["pid"]) or not _is_dnpg(p["pid"]):
        raise UserError(f"{key} is not running")
    os.kill(p["pid"], signal.SIGKILL)
    return f"killed {key} (pid {p['pid']}) in round {h.status().get('round', '?')}"


def request_restart(h: RunHandle, who: str, timeout: float = 10.0) -> str:
    """Ask the supervising ``dnpg run`` (RUN_DIR/control/) to start a dead process again; its answer."""
    key = h.who(who)
    if not h.supervised():
        raise UserError(f"{h.path}: no dnpg run is supervising this run any more")
    ctl = h.path / "control"
    req = ctl / f"{uuid.uuid4().hex[:12]}.req"
    atomic_write(req, json.dumps({"process": key}), fsync=False)  # the supervisor reads *.req: whole or not there
    done = req.with_suffix(".done")
    deadline = time.monotonic() + timeout
    while not done.exists():
        if time.monotonic() > deadline:
            req.unlink(missing_ok=True)
            raise UserError(f"dnpg run did not answer within {timeout:.0f} s")
        time.sleep(0.05)
    result = json.loads(done.read_text())
    done.unlink(missing_ok=True)
    if not result.get("ok"):
        raise UserError(result.get("detail", "restart refused"))
    return result["detail"]


def isolate_agents(h: RunHandle, agents: list[str | int], rounds: str | None = None) -> str:
    """Control(isolate) to the coordinator, acknowledged; the answer ``dnpg isolate`` prints."""
    ids = sorted({h.agent(a) for a in agents})
    first, last = parse_rounds(rounds)
    ack = send_control(h, "isolate", ids, first, last)
    if not ack["ok"]:
        raise UserError(ack["detail"])
    until = f" until round {last}" if last is not None else " until healed"
    return f"isolated agents {', '.join(map(str, ids))} from round {ack['first']}{until}"


def heal_agents(h: RunHandle, agents: list[str | int]) -> str:
    ids = sorted({h.agent(a) for a in agents})
    ack = send_control(h, "heal", ids, None, None)
    if not ack["ok"]:
        raise UserError(ack["detail"])
    return f"healed agents {', '.join(map(str, ids))} from round {ack['first']}"


def stop_run(h: RunHandle) -> str:
    ack = send_control(h, "stop", [], None, None)
    return f"stopping after round {ack['first'] - 1}: {ack['first']} rounds"


def register(app: typer.Typer) -> None:
    RunArg = typer.Argument(..., help="run directory of a dnpg run")

    @app.command()
    def kill(run_dir: Path = RunArg, who: str = typer.Argument(..., help="agent id, router, coordinator or envserver")):
        """SIGKILL one process of a running dnpg run (its PID from processes.json)."""
        typer.echo(kill_process(RunHandle(run_dir), who))

    @app.command()
    def restart(run_dir: Path = RunArg, who: str = typer.Argument(..., help="agent id, router, coordinator or envserver"),
                timeout: float = typer.Option(10.0, "--timeout", help="seconds to wait for dnpg run")):
        """Start a dead process again; it resumes from its checkpoint at the next round boundary."""
        typer.echo(request_restart(RunHandle(run_dir), who, timeout))

    @app.command()
    def isolate(run_dir: Path = RunArg, agents: List[str] = typer.Argument(..., help="agent ids"),
                rounds: Optional[str] = typer.Option(None, "--rounds", help="A:B = rounds A..B-1 (default: from the next round until healed)")):
        """Cut agents from every graph from the next round boundary (consensus without them)."""
        typer.echo(isolate_agents(RunHandle(run_dir), agents, rounds))

    @app.command()
    def heal(run_dir: Path = RunArg, agents: List[str] = typer.Argument(..., help="agent ids")):
        """Link isolated agents again from the next round boundary."""
        typer.echo(heal_agents(RunHandle(run_dir), agents))

    @app.command()
    def stop(run_dir: Path = RunArg):
        """Finish a run early: the current round is the last one trained; everything written so far is kept."""
        typer.echo(stop_run(RunHandle(run_dir)))

    @app.command()
    def status(run_dir: Path = RunArg, as_json: bool = typer.Option(False, "--json", help="print JSON")):
        """Live / dead / isolated per agent, the current round, the last J, stalls."""
        h = RunHandle(run_dir)
        st = h.status()
        procs = {}
        for key in [f"agent-{i}" for i in range(1, h.n + 1)] + ["router", "coordinator", "envserver"]:
            p = h.current(key)
            procs[key] = {"pid": p["pid"] if p else None, "running": bool(p) and _pid_alive(p["pid"])}
        agents = {}
        for i in range(1, h.n + 1):
            run_ok = procs[f"agent-{i}"]["running"]
            state = "dead" if not run_ok else "isolated" if i in st.get("isolated", []) else \
                "live" if i in st.get("live", []) or not st else "joining"
            agents[str(i)] = {"state": state, "pid": procs[f"agent-{i}"]["pid"]}
        out = {"run": h.info["run"], "supervised": h.supervised(), "round": st.get("round"), "rounds": st.get("rounds"),
               "rows": st.get("rows"), "finished": st.get("finished", False), "last_J": st.get("last_J"),
               "agents": agents, "processes": {k: v for k, v in procs.items() if not k.startswith("agent")},
               "resends": st.get("resends", 0), "max_stall_s": st.get("max_stall_s", 0.0),
               "events": st.get("events", [])[-5:]}
        if as_json:
            typer.echo(json.dumps(out, indent=1))
            return
        J = f"{out['last_J']:.6f}" if out["last_J"] is not None else "-"
        typer.echo(f"run {out['run']}  round {out['round']}/{out['rounds']}  rows {out['rows']}  last J {J}  "
                   f"{'finished' if out['finished'] else 'running' if out['supervised'] else 'not supervised'}")
        for k, v in out["processes"].items():
            typer.echo(f"  {k:<12} {'up' if v['running'] else 'DOWN':<9} pid {v['pid']}")
        for i, a in agents.items():
            typer.echo(f"  agent {i:<6} {a['state']:<9} pid {a['pid']}")
        typer.echo(f"  stalls: {out['resends']} re-requested rounds, worst stall {out['max_stall_s']:.2f} s")
        for e in out["events"]:
            typer.echo(f"  round {e['round']:>5}  {e['event']}  {e.get('agents', '')}")
