"""``dnpg run`` and the per-process commands (router, coordinator, envserver, agent).

``dnpg run`` starts every role as its own OS process (subprocess, never fork) on loopback
with a free port, writes processes.json, shows a progress line read from metrics.jsonl, and
ends with the summary. Ctrl-C stops every child within 5 s. A child that dies is reported by
role, id and exit status and the run goes on (dnpg.supervisor: restarts, scheduled faults, chaos).
"""
from __future__ import annotations

import os
import shutil
import signal
import time
import uuid
from pathlib import Path
from typing import List, Optional

import typer

from dnpg.errors import UserError
from dnpg.run import zygote
from dnpg.run.supervisor import Supervisor, chaos_faults, spawn, stop_children
from dnpg.net.security import TEST_CHANNEL_ENV, provision
from dnpg.net.local import free_port

ConnectOpt = typer.Option(..., "--connect", help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
RunDirOpt = typer.Option(..., "--run-dir", help="run directory holding config.toml and run.json")
RunOpt = typer.Option(None, "--run", help="run id (default: from RUN_DIR/run.json)")
SecretOpt = typer.Option(None, "--secret", help="credentials file (RUN_DIR/secrets/<user>.secret, written by dnpg run / "
                         "dnpg prepare; with --tls it holds the run's CA, this process's certificate and key)")


def launch(scenario: Path, out: Path, overrides: list[str], progress: bool = True,
           record: str = "sample", record_every: int = 10, chaos: int | None = None, chaos_kills: int = 5,
           auth: bool = True, listen: str | None = None, tls: bool = False,
           dashboard: tuple[str, int] | None = None) -> dict:
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    from dnpg.run.display import Display
    from dnpg.store.rundir import RunDir
    from dnpg.net.tls import check_endpoints, router_names
    from dnpg.threads import compact_malloc
    if tls and not auth:
        raise UserError("--tls needs the run's users and their certificates: not with --no-auth")
    if listen is not None:
        check_endpoints([listen], tls, "--listen")
    from dnpg.envs.probe import resolve
    # a PettingZoo env is probed in a child process: this one (the template of every role) never imports it
    problem = Problem(resolve(load_scenario(scenario, overrides)))
    _ = problem.d, problem.schedule
    sc = problem.scenario
    run = f"run-{uuid.uuid4().hex[:8]}"
    rd = RunDir(out).create(sc)
    for stale in ("summary.json", "status.json", "messages.mcap", "process_events.jsonl", "decisions.jsonl"):
        (rd.path / stale).unlink(missing_ok=True)
    shutil.rmtree(rd.path / "checkpoints", ignore_errors=True)  # a new run never resumes an old one's state
    shutil.rmtree(rd.path / "control", ignore_errors=True)
    from dnpg.net.endpoints import local_connect, parse_endpoint
    if listen is not None:  # several hosts: the router listens there; local children connect through it
        port = parse_endpoint(listen)[2]
        endpoint, connect = listen, local_connect(listen)
    else:
        port = free_port()
        endpoint = connect = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    rd.write_json("run.json", {"run": run, "router": endpoint, "connect": connect, "scenario": str(scenario),
                               "launcher_pid": os.getpid()})
    faults = [f.model_dump() for f in sc.faults if f.action in ("kill", "restart", "freeze", "thaw")]
    if chaos is not None:
        faults += chaos_faults(chaos, problem.n, sc.train.rounds, chaos_kills)
    sup = Supervisor(rd, problem.n, faults, sc.runtime.dead_timeout_s)
    board = start_dashboard(rd.path, *dashboard) if dashboard else None  # dnpg dashboard, its own process
    lease = ["--lease-ms", str(int(sc.runtime.lease_s * 1000))]
    interrupted = {"flag": False}
    old = signal.signal(signal.SIGINT, lambda *_: interrupted.__setitem__("flag", True))
    old_term = signal.signal(signal.SIGTERM, lambda *_: interrupted.__setitem__("flag", True))
    try:
        ready = rd.path / "logs" / "router.ready"
        ready.unlink(missing_ok=True)
        # per-process credentials + the router's ACL (dnpg.net.security); auth=False: an open router (--no-auth)
        # --tls: a per-run CA, every user's certificate in its secret file, the router's (dnpg.net.tls)
        sec = provision(rd.path, problem, run, test_channel=os.environ.get(TEST_CHANNEL_ENV) == "1",
                        tls_names=router_names([endpoint, connect]) if tls else None) if auth else None
        secret = (lambda user: ["--secret", str(sec.secret(user))]) if sec else (lambda user: [])
        compact_malloc(problem.init.W0_np.size * 8)  # a rule from W_i's size (dnpg.threads), before any child
        if zygote.enabled():  # the template every other child is forked from (never Zenoh in this process)
            zygote.warm(problem)
        router = spawn("router", 0, ["--listen", endpoint, "--ready-file", str(ready), *lease]
                       + (["--dictionary", str(sec.dictionary), "--acl", str(sec.acl)] if sec else ["--no-auth"])
                       + (["--tls", str(sec.tls)] if sec and sec.tls else []), rd.path)
        router.port = port
        sup.add(router)
        _wait(lambda: ready.exists() or router.proc.poll() is not None, 30, interrupted)
        if router.proc.poll() is not None:
            raise UserError(f"router exited with status {router.proc.returncode} (see {router.log_path})")
        common = ["--connect", connect, "--run-dir", str(rd.path), "--run", run]
        # message log (dnpg.msglog.recorder): the recorder starts first and the coordinator (which starts round 0) only
        # once the recorder's subscriber is declared (logs/recorder.ready), so the log holds round 0;
        # envserver and agents start meanwhile
        recorder = None
        if record != "off":
            rec_ready = rd.path / "logs" / "recorder.ready"
            rec_ready.unlink(missing_ok=True)
            recorder = sup.add(spawn("recorder", 0, common + secret("recorder") + ["--record", record, "--every",
                                                              str(record_every), "--ready-file", str(rec_ready)], rd.path))
        sup.add(spawn("envserver", 0, common + secret("envserver"), rd.path))
        for i in range(1, problem.n + 1):
            sup.add(spawn("agent", i, common + secret(f"agent-{i}") + ["--id", str(i)], rd.path))
        if recorder is not None:
            _wait(lambda: rec_ready.exists() or recorder.proc.poll() is not None, 30, interrupted, "the recorder")
            if recorder.proc.poll() is not None:
                raise UserError(f"recorder exited with status {recorder.proc.returncode} (see {recorder.log_path})")
        sup.add(spawn("coordinator", 0, common + secret("coordinator"), rd.path))
        bar = Display(sc.train.rounds, f"run {sc.name}", enabled=progress)
        seen, t0, last_size = 0, time.monotonic(), -1
        while True:
            if interrupted["flag"]:
                raise KeyboardInterrupt
            coord = sup.current("coordinator")
            finished = (rd.path / "summary.json").exists()  # written by the coordinator before it sends Stop
            if coord.proc.poll() not in (None, 0):
                refused = (rd.read_json("status.json") if (rd.path / "status.json").exists() else {}).get("refused")
                if refused:  # the coordinator stopped the run (its processes would not compute alike)
                    raise UserError(f"run refused: {refused}")
            sup.poll(finished)
            mpath = rd.path / "metrics.jsonl"
            size = mpath.stat().st_size if mpath.exists() else 0
            rows = rd.metrics() if size != last_size else []  # re-read only when a row was appended
            last_size = size
            if rows and len(rows) != seen:
                seen = len(rows)
                r = rows[-1]
                steps = seen * sc.critic.T_c / max(time.monotonic() - t0, 1e-9)
                bar.update(seen, J=f"{r['J']:.5f}" if r.get("J") is not None else "-",
                           steps_s=f"{steps:.0f}", live=f"{len(r.get('live', []))}/{problem.n}")
            if finished and coord.proc.poll() == 0:  # after the last rows were shown
                break
            time.sleep(0.1)
        bar.close()
        deadline = time.monotonic() + 10
        while any(c.proc.poll() is None for c in sup.children if c.role != "router") and time.monotonic() < deadline:
            time.sleep(0.05)
        summary = rd.read_json("summary.json")
        summary["processes"] = len(sup.children)
        summary["process_events"] = sup.events
        rd.write_json("summary.json", summary)
        return summary
    except KeyboardInterrupt:
        raise UserError("interrupted: every process stopped", ) from None
    finally:
        stop_children(sup.children)
        sup.write_processes()
        if board is not None:
            board.terminate()
            board.wait(5)
        signal.signal(signal.SIGINT, old)
        signal.signal(signal.SIGTERM, old_term)


def _wait(pred, timeout: float, interrupted: dict, what: str = "the router") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if interrupted["flag"]:
            raise KeyboardInterrupt
        if time.monotonic() > deadline:
            raise UserError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


def start_dashboard(run_dir: Path, host: str, port: int, timeout: float = 60.0):
    """``dnpg run --dashboard``: ``dnpg dashboard RUN_DIR`` as a subprocess (it opens Zenoh sessions for its controls,
    which this process must never do: it forks), output to logs/dashboard.log (mode 0600: it holds the token);
    prints its URL once it listens. Bad input (a port in use) is its one line, exit 2."""
    import subprocess
    import sys
    log = run_dir / "logs" / "dashboard.log"
    log.unlink(missing_ok=True)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    proc = subprocess.Popen([sys.executable, "-m", "dnpg.cli", "dashboard", str(run_dir), "--host", host, "--port",
                             str(port), "--watch-pid", str(os.getpid())], stdout=fd, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    os.close(fd)
    deadline = time.monotonic() + timeout
    try:
        while "?token=" not in (text := log.read_text()):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise UserError(f"dnpg dashboard did not start: "
                                f"{text.strip().splitlines()[-1] if text.strip() else 'no answer'}")
            time.sleep(0.05)
    except BaseException:
        proc.kill()
        proc.wait(5)
        raise
    typer.echo(next(line for line in text.splitlines() if "?token=" in line).strip(), err=True)
    return proc


def print_summary(out: Path, s: dict) -> None:
    typer.echo("")
    typer.echo(f"  run        {s['run']} ({s['mode']}, {s.get('processes', '?')} processes, {s['agents']} agents)")
    typer.echo(f"  scenario   {s['scenario']}  seed {s['seed']}  rounds {s['rounds']}  wall {s['wall_s']:.1f} s")
    typer.echo(f"  J          {s['J_initial']:.6f} -> {s['J_final']:.6f}" +
               (f" +- {s['J_final_half_width']:.6f} (Monte Carlo, 95%)" if s.get("J_final_half_width") else "") +
               (f"   J* {s['J_star']:.6f}   gap {100 * s['gap']:.2f}%" if s.get("gap") is not None else ""))
    for k, d in s["digests"].items():
        typer.echo(f"  agent {k:>3}  theta {d['theta'][:16]}  W {d['W'][:16]}")
    log = f"  {out}/messages.mcap" if (Path(out) / "messages.mcap").exists() else ""
    typer.echo(f"  results    {out}/summary.json  {out}/metrics.jsonl  {out}/processes.json  {out}/logs/{log}")


def register(app: typer.Typer) -> None:
    @app.command()
    def run(scenario: Path, out: Path = typer.Option(..., "--out", help="run directory to write"),
            set_: Optional[List[str]] = typer.Option(None, "--set", help="override: section.key=value"),
            quiet: bool = typer.Option(False, "--quiet", help="no progress line"),
            # message log (dnpg.msglog.recorder): a recorder process writes RUN_DIR/messages.mcap
            record: str = typer.Option("sample", "--record", help="message log RUN_DIR/messages.mcap: sample (the "
                                       "default: every message with its digest, a few vectors) | all | off"),
            record_every: int = typer.Option(10, "--record-every",
                                             help="with --record sample: full vectors every R-th round"),
            chaos: Optional[int] = typer.Option(None, "--chaos", help="random agent kills and restarts from this seed"),
            chaos_kills: int = typer.Option(5, "--chaos-kills", min=1, help="with --chaos: how many kills"),
            no_auth: bool = typer.Option(False, "--no-auth", help="no credentials and no access control (open router)"),
            listen: Optional[str] = typer.Option(None, "--listen", help="router endpoint, e.g. tcp/0.0.0.0:7447 "
                                                 "(default: tcp/127.0.0.1:<free port>)"),
            tls: bool = typer.Option(False, "--tls", help="TLS with a per-run CA: every link encrypted, every "
                                     "process presents its own certificate (default endpoint tls/127.0.0.1:<free port>)"),
            dashboard: bool = typer.Option(False, "--dashboard", help="a live web page of the run (dnpg dashboard)"),
            dashboard_port: int = typer.Option(0, "--dashboard-port", help="with --dashboard (0: a free port)"),
            dashboard_host: str = typer.Option("127.0.0.1", "--dashboard-host", help="with --dashboard")):
        """Run Algorithm 1 with one OS process per agent, an envserver, a coordinator and a Zenoh router."""
        from dnpg.msglog.recorder import check_record_options
        check_record_options(record, record_every)
        if listen is not None:
            from dnpg.net.endpoints import parse_endpoint
            parse_endpoint(listen)
        s = launch(scenario, out, set_ or [], progress=not quiet, record=record, record_every=record_every,
                   chaos=chaos, chaos_kills=chaos_kills, auth=not no_auth, listen=listen, tls=tls,
                   dashboard=(dashboard_host, dashboard_port) if dashboard else None)
        print_summary(out, s)

    @app.command()
    def router(listen: List[str] = typer.Option(["tcp/127.0.0.1:7447"], "--listen",
                                                help="endpoint to listen on (repeatable; other hosts: tcp/0.0.0.0:PORT)"),
               ready_file: Optional[str] = typer.Option(None, "--ready-file"),
               lease_ms: Optional[int] = typer.Option(None, "--lease-ms"),
               dictionary: Optional[str] = typer.Option(None, "--dictionary", help="user:password file "
                                                        "(RUN_DIR/secrets/router.dictionary): require authentication"),
               acl: Optional[str] = typer.Option(None, "--acl", help="access_control JSON (RUN_DIR/secrets/router.acl.json)"),
               tls: Optional[str] = typer.Option(None, "--tls", help="RUN_DIR/secrets/router.tls.json: tls/ endpoints, "
                                                 "client certificates of the run's CA required"),
               no_auth: bool = typer.Option(False, "--no-auth", help="an open router: no authentication, no ACL")):
        """A Zenoh router hosted in Python (every other process is its client); --dictionary and --acl, or --no-auth."""
        from dnpg.net.router import main as router_main
        raise typer.Exit(router_main(listen, ready_file, lease_ms, dictionary, acl, tls, no_auth))

    @app.command()
    def coordinator(connect: List[str] = ConnectOpt, run_dir: Path = RunDirOpt, run: Optional[str] = RunOpt,
                    secret: Optional[Path] = SecretOpt):
        """The round clock: starts rounds, collects reports, writes metrics.jsonl and summary.json."""
        from coordinator.shell import coordinator_main
        raise typer.Exit(coordinator_main(run_dir, connect, run, secret))

    @app.command()
    def envserver(connect: List[str] = ConnectOpt, run_dir: Path = RunDirOpt, run: Optional[str] = RunOpt,
                  secret: Optional[Path] = SecretOpt):
        """The world: samples transitions, routes private rewards, evaluates J."""
        from envserver.shell import envserver_main
        raise typer.Exit(envserver_main(run_dir, connect, run, secret))

    # message log (dnpg.msglog): the recorder process and `dnpg logs info/echo/stats`
    @app.command(hidden=True)
    def recorder(connect: List[str] = ConnectOpt, run_dir: Path = RunDirOpt, run: Optional[str] = RunOpt,
                 record: str = typer.Option("sample", "--record", help="sample | all"),
                 every: int = typer.Option(10, "--every", help="with --record sample: full vectors every R-th round"),
                 ready_file: Optional[str] = typer.Option(None, "--ready-file"),
                 out_file: Optional[Path] = typer.Option(None, "--out", help="log file (default RUN_DIR/messages.mcap)"),
                 secret: Optional[Path] = SecretOpt):
        """The message recorder: every message of the run to RUN_DIR/messages.mcap."""
        from dnpg.msglog.process import recorder_main
        raise typer.Exit(recorder_main(run_dir, connect, run, record, every, ready_file, out_file, secret))

    from dnpg.msglog.logs import register as register_logs
    register_logs(app)
    from dnpg.run.deploy import register as register_deploy  # dnpg prepare (several hosts, containers)
    register_deploy(app)

    @app.command()
    def agent(id_: int = typer.Option(..., "--id", help="agent id, 1..N"), connect: List[str] = ConnectOpt,
              run_dir: Path = RunDirOpt, run: Optional[str] = RunOpt, secret: Optional[Path] = SecretOpt):
        """One agent: its private reward, critic W_i and actor theta_i."""
        from agent.shell import agent_main
        raise typer.Exit(agent_main(run_dir, id_, connect, run, secret))
