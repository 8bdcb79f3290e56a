"""``dnpg run``'s supervision of its children: deaths, restarts, scheduled faults, chaos.

Every child is an OS process (subprocess, own session). The supervisor

* reports a child that dies (role, id, exit status, round) and lets the run go on: agents are
  dropped from the live set by the coordinator; the router, the coordinator or the envserver
  may be restarted (``dnpg restart``), and the run fails only when one of them stays dead for
  ``runtime.dead_timeout_s``;
* executes restart requests that ``dnpg restart`` drops in RUN_DIR/control/ (the restarted process
  resumes from its checkpoint) and keeps processes.json current (every PID it ever started);
* executes the kill / restart / freeze / thaw entries of ``[[faults]]`` and of ``--chaos SEED`` at their rounds.
"""
from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dnpg.errors import UserError
from dnpg.run import zygote
from dnpg.threads import limit_env
from dnpg.store.rundir import RunDir, atomic_write

ORDER = ["agent", "envserver", "coordinator", "recorder", "router"]


@dataclass
class Child:
    role: str
    ident: int
    proc: subprocess.Popen | zygote.Forked
    log_path: Path
    args: list[str] = field(default_factory=list)
    port: int | None = None
    reported: bool = False  # its death was reported
    died_at: float | None = None

    @property
    def name(self) -> str:
        return self.role if self.role in ORDER[1:] else f"{self.role} {self.ident}"

    @property
    def key(self) -> str:
        return self.role if self.role in ORDER[1:] else f"agent-{self.ident}"


def spawn(role: str, ident: int, args: list[str], rd: Path) -> Child:
    """Start ``dnpg ROLE ARGS`` as a child in its own session (a Ctrl-C on the terminal reaches ``dnpg run`` only,
    which stops the children in order), output to logs/<role>-<id>.log: forked from the warm template
    (dnpg.run.zygote), the router with subprocess."""
    log_path = rd / "logs" / f"{role}-{ident}.log"
    env = limit_env({**os.environ, "PYTHONUNBUFFERED": "1"})  # one OpenMP/BLAS thread per child
    if role != "router" and zygote.enabled():
        return Child(role, ident, zygote.fork_role(role, list(args), log_path, env), log_path, list(args))
    logf = open(log_path, "ab")
    proc = subprocess.Popen([sys.executable, "-m", "dnpg.cli", role, *args], stdout=logf, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    logf.close()
    return Child(role, ident, proc, log_path, list(args))


def stop_children(children: list[Child], grace: float = 3.0) -> None:
    """SIGTERM every live child, the router last (its clients close faster while it is still there),
    SIGKILL whatever is left after ``grace``."""
    def term(group: list[Child], until: float) -> None:
        for c in group:
            if c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for c in group:
            try:
                c.proc.wait(max(0.0, until - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass

    deadline = time.monotonic() + grace
    order = sorted(children, key=lambda c: ORDER.index(c.role))
    term([c for c in order if c.role != "router"], deadline - 0.5)
    term([c for c in order if c.role == "router"], deadline)
    for c in order:
        if c.proc.poll() is None:
            c.proc.kill()
            c.proc.wait(2)


def last_error(log_path: Path) -> str:
    """The one line a process that exited with status 2 left in its log ("error: ...")."""
    try:
        lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.startswith("error: ")]
    except OSError:
        lines = []
    return lines[-1].removeprefix("error: ") if lines else "exited with status 2"


def exit_status(code: int) -> str:
    if code < 0:
        try:
            return f"{code} (killed by {signal.Signals(-code).name})"
        except ValueError:
            return str(code)
    return str(code)


def chaos_faults(seed: int, n: int, rounds: int, kills: int) -> list[dict]:
    """``kills`` random agent kills, each followed by its restart 1-3 rounds later, spread over the run."""
    rng = random.Random(seed)
    out, span, back = [], max(rounds - 4, 1), {}
    for e in range(kills):
        r = 1 + (e * span) // max(kills, 1) + rng.randrange(max(span // max(kills, 1), 1))
        agent = rng.choice([i for i in range(1, n + 1) if back.get(i, -1) < r] or [1])  # one that is up
        back[agent] = r + rng.randint(1, 3)
        out.append({"round": r, "action": "kill", "agents": [agent], "target": "agents"})
        out.append({"round": back[agent], "action": "restart", "agents": [agent], "target": "agents"})
    return out


class Supervisor:
    def __init__(self, rd: RunDir, n: int, faults: list[dict], dead_timeout_s: float, log=None):
        self.rd, self.n = rd, n
        self.children: list[Child] = []  # every child ever started (processes.json lists them all)
        self.faults = sorted(faults, key=lambda f: f["round"])  # stable: same-round entries keep their order
        self.due: dict[int, float] = {}  # id(fault) -> when the run reached its round
        self.dead_timeout_s = dead_timeout_s
        self.events: list[dict] = []
        self.k = -1  # the run's current round as of the last poll
        self.say = log or (lambda line: print(line, file=sys.stderr, flush=True))
        (rd.path / "control").mkdir(exist_ok=True)

    # ---- bookkeeping --------------------------------------------------------------------------
    def add(self, c: Child) -> Child:
        self.children.append(c)
        self.write_processes()
        return c

    def current(self, key: str) -> Child | None:
        found = [c for c in self.children if c.key == key]
        return found[-1] if found else None

    def write_processes(self) -> None:
        host = socket.gethostname()
        self.rd.write_json("processes.json", [
            {"role": c.role, "id": c.ident, "pid": c.proc.pid, "host": host, "port": c.port,
             "log": str(c.log_path.relative_to(self.rd.path)), "current": c is self.current(c.key)}
            for c in self.children])

    def _read_round(self) -> int:
        """The coordinator's current round (status.json), read once per poll."""
        try:
            return int(json.loads((self.rd.path / "status.json").read_text())["round"])
        except (OSError, ValueError, KeyError):
            return -1

    def _event(self, event: str, who: str, **fields) -> None:
        self.events.append({"round": self.k, "event": event, "process": who, **fields,
                            "at": round(time.time(), 3)})
        with open(self.rd.path / "process_events.jsonl", "a") as f:  # live (summary.json has them at the end)
            f.write(json.dumps(self.events[-1]) + "\n")

    # ---- what happens every tick --------------------------------------------------------------
    def poll(self, finished: bool) -> None:
        now = time.monotonic()
        self.k = self._read_round()
        for c in self.children:
            if c.proc.poll() is None or c.reported or (finished and c.proc.returncode == 0):
                continue
            c.reported, c.died_at = True, now
            if c.role == "envserver" and c.proc.returncode == 2 and c is self.current(c.key) and not finished:
                # its env failed (NaN in a state, an env that does not match its spec, ...): a restart would fail
                # the same way, so the run stops here; finished rounds and every checkpoint stay as they are
                self._event("exited", c.key, pid=c.proc.pid, status=c.proc.returncode)
                raise UserError(f"envserver: {last_error(c.log_path)}; run stopped in round {self.k} "
                                f"(log: {c.log_path})")
            if c is self.current(c.key):
                self.say(f"dnpg run: {c.name} (pid {c.proc.pid}) exited with status {exit_status(c.proc.returncode)} "
                         f"in round {self.k}; the run goes on (log: {c.log_path})")
            self._event("exited", c.key, pid=c.proc.pid, status=c.proc.returncode)
        for c in self.children:
            if c.role in ("router", "coordinator", "envserver") and c is self.current(c.key) and c.died_at \
                    and not finished and now - c.died_at > self.dead_timeout_s:
                raise UserError(f"{c.name} (pid {c.proc.pid}) exited with status {exit_status(c.proc.returncode)} "
                                f"and was not restarted within {self.dead_timeout_s:.0f} s; run stopped (log: {c.log_path})")
        self._requests()
        self._scheduled()

    def _requests(self) -> None:
        for req in sorted((self.rd.path / "control").glob("*.req")):
            try:
                ask = json.loads(req.read_text())
                result = self.restart(ask["process"])
            except UserError as e:
                result = {"ok": False, "detail": str(e)}
            except (OSError, ValueError, KeyError) as e:
                result = {"ok": False, "detail": f"bad request ({type(e).__name__})"}
            atomic_write(req.with_suffix(".done"), json.dumps(result), fsync=False)
            req.unlink(missing_ok=True)

    def _scheduled(self) -> None:
        """Every entry whose round the run reached and whose ``after_s`` has passed since. Each waits on its own: a
        later entry waits only for the earlier ones of its own processes (a thaw 2.5 s off does not hold back another
        agent's kill, which the rounds would otherwise run past)."""
        k, now, waiting, left = self.k, time.monotonic(), set(), []
        for f in self.faults:
            names = [f"agent-{i}" for i in f["agents"]] if f.get("target", "agents") == "agents" else [f["target"]]
            if f["round"] > k:
                left.append(f)
                continue
            due = self.due.setdefault(id(f), now) + f.get("after_s", 0.0)
            if now < due or waiting.intersection(names):  # the run reached its round; it waits (a router restart:
                waiting.update(names)                     # the rounds stand still meanwhile)
                left.append(f)
                continue
            for who in names:
                try:
                    if f["action"] == "kill":
                        self.kill(who)
                    elif f["action"] == "restart":
                        self.restart(who)
                    elif f["action"] in ("freeze", "thaw"):
                        self.signal(who, f["action"])
                except UserError as e:
                    self.say(f"dnpg run: scheduled {f['action']} of {who} at round {f['round']}: {e}")
        self.faults = left

    # ---- actions ------------------------------------------------------------------------------
    def kill(self, who: str) -> int:
        c = self.current(who)
        if c is None or c.proc.poll() is not None:
            raise UserError(f"{who} is not running")
        c.proc.kill()
        try:
            c.proc.wait(5)  # SIGKILL: gone at once (a restart right after it finds it dead)
        except subprocess.TimeoutExpired:
            pass
        self._event("kill", who, pid=c.proc.pid)
        self.say(f"dnpg run: killed {c.name} (pid {c.proc.pid}, SIGKILL) in round {self.k}")
        return c.proc.pid

    def signal(self, who: str, action: str) -> None:
        """freeze (SIGSTOP) or thaw (SIGCONT) a running process."""
        c = self.current(who)
        if c is None or c.proc.poll() is not None:
            raise UserError(f"{who} is not running")
        os.kill(c.proc.pid, signal.SIGSTOP if action == "freeze" else signal.SIGCONT)
        self._event(action, who, pid=c.proc.pid)
        self.say(f"dnpg run: {'froze' if action == 'freeze' else 'thawed'} {c.name} (pid {c.proc.pid}) in round {self.k}")

    def restart(self, who: str) -> dict:
        c = self.current(who)
        if c is None:
            raise UserError(f"unknown process {who!r}")
        if c.proc.poll() is None:
            raise UserError(f"{c.name} is still running (pid {c.proc.pid}); kill it first")
        if (self.rd.path / "summary.json").exists():
            raise UserError("the run has finished; nothing to restart")
        if c.role == "router":  # same endpoint: the clients reconnect by themselves
            ready = self.rd.path / "logs" / "router.ready"
            ready.unlink(missing_ok=True)
        new = spawn(c.role, c.ident, c.args, self.rd.path)
        new.port = c.port
        self.add(new)
        self._event("restart", who, pid=new.proc.pid)
        self.say(f"dnpg run: restarted {new.name} (pid {new.proc.pid}) in round {self.k}")
        return {"ok": True, "pid": new.proc.pid, "detail": f"restarted {new.name} (pid {new.proc.pid})"}

    def live_agents(self) -> int:
        return sum(1 for i in range(1, self.n + 1)
                   if (c := self.current(f"agent-{i}")) is not None and c.proc.poll() is None)
