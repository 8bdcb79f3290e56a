"""The processes of one nemesis run (bench/chaos.py), each started as on its own host -- ``dnpg prepare``, then the
router, the recorder, the eavesdropper (bench/_eavesdrop.py), the envserver, the agents and the coordinator, each
with only its own secret -- in the network namespaces of tests/netns.py (or on loopback), and the nemesis's hands on
them: kill, signal, respawn, the CLI, links down and up."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.netns import DNPG_BIN, Namespaces  # noqa: E402

LEASE_S = 2.0  # runtime.lease_s (the default)
PORT = 7447


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """One run's processes, each started like on its own host, and the nemesis's hands on them."""

    def __init__(self, run_dir: Path, rounds: int, n: int, ns: Namespaces | None):
        self.run_dir, self.n, self.ns = run_dir, n, ns
        self.logs, self.secrets = run_dir / "logs", run_dir / "secrets"
        self.procs: dict[str, subprocess.Popen] = {}
        self.history: list[dict] = []
        self.started: list[subprocess.Popen] = []
        self.port = PORT if ns else free_port()
        self.router_ep = f"tcp/{ns.router_addr(1)}:{PORT}" if ns else f"tcp/127.0.0.1:{self.port}"
        sets = ["train.rounds=%d" % rounds, "critic.T_c=20", "runtime.resend_s=1.0"]
        subprocess.run([*DNPG_BIN, "prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router",
                        self.router_ep, *[a for s in sets for a in ("--set", s)]], cwd=ROOT, check=True,
                       capture_output=True, text=True, timeout=300)
        self.run = json.loads((run_dir / "run.json").read_text())["run"]

    def _popen(self, name: str, where: str | None, args: list[str]) -> subprocess.Popen:
        cmd = ([*(["ip", "netns", "exec", where] if where else []), *DNPG_BIN, *args])
        with open(self.logs / f"{name}.log", "ab") as f:
            p = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True)
        self.started.append(p)
        return p

    def _args(self, name: str) -> tuple[str | None, list[str]]:
        ns, rd, sec = self.ns, str(self.run_dir), lambda u: ["--secret", str(self.secrets / f"{u}.secret")]  # noqa: E731
        local = ["--connect", f"tcp/127.0.0.1:{self.port}", "--run-dir", rd]
        home = ns.router if ns else None
        if name == "router":
            listen = [a for i in (ns.agents if ns else ()) for a in ("--listen", f"tcp/{ns.router_addr(i)}:{PORT}")]
            return home, ["router", "--listen", f"tcp/127.0.0.1:{self.port}", *listen, "--dictionary",
                          str(self.secrets / "router.dictionary"), "--acl", str(self.secrets / "router.acl.json"),
                          "--ready-file", str(self.logs / "router.ready"), "--lease-ms", str(int(LEASE_S * 1000))]
        if name == "recorder":
            return home, ["recorder", *local, *sec("recorder"), "--record", "sample", "--ready-file",
                          str(self.logs / "recorder.ready")]
        if name in ("envserver", "coordinator"):
            return home, [name, *local, *sec(name)]
        i = int(name.split("-")[1])
        ep = f"tcp/{ns.router_addr(i)}:{PORT}" if ns else f"tcp/127.0.0.1:{self.port}"
        return (ns.agents[i] if ns else None), ["agent", "--id", str(i), "--connect", ep, "--run-dir", rd,
                                                *sec(f"agent-{i}")]

    def spawn(self, name: str) -> None:
        where, args = self._args(name)
        self.procs[name] = p = self._popen(name, where, args)
        role, ident = (name.split("-")[0], int(name.split("-")[1])) if name.startswith("agent-") else (name, 0)
        self.history.append({"role": role, "id": ident, "pid": p.pid, "host": socket.gethostname(), "port": None,
                             "log": f"logs/{name}.log", "name": name})
        # processes.json as dnpg run writes it (dnpg status, dnpg isolate read it)
        (self.run_dir / "processes.json").write_text(json.dumps(
            [{**{k: v for k, v in h.items() if k != "name"}, "current": h["pid"] == self.procs[h["name"]].pid}
             for h in self.history], indent=1))

    def start(self, eavesdrop: Path) -> None:
        self.logs.mkdir(exist_ok=True)
        self.spawn("router")
        wait(lambda: (self.logs / "router.ready").exists(), 60, "the router")
        self.spawn("recorder")
        wait(lambda: (self.logs / "recorder.ready").exists(), 120, "the recorder")
        where = self.ns.agents[1] if self.ns else None
        ep = f"tcp/{self.ns.router_addr(1)}:{PORT}" if self.ns else f"tcp/127.0.0.1:{self.port}"
        self.spy = subprocess.Popen([*(["ip", "netns", "exec", where] if where else []), sys.executable,
                                     str(ROOT / "bench" / "_eavesdrop.py"), ep, str(self.secrets / "agent-1.secret"),
                                     self.run, str(self.n), "1", str(eavesdrop)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                    stderr=open(self.logs / "eavesdrop.log", "ab"), start_new_session=True)
        self.started.append(self.spy)
        wait(lambda: Path(str(eavesdrop) + ".ready").exists(), 60, "the eavesdropper")
        for name in ["envserver", *(f"agent-{i}" for i in range(1, self.n + 1))]:
            self.spawn(name)
        self.spawn("coordinator")

    def status(self) -> dict:
        try:
            return json.loads((self.run_dir / "status.json").read_text())
        except (OSError, ValueError):
            return {}

    def round(self) -> int:
        return int(self.status().get("round", -1) or -1)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
            p.wait(10)

    def signal(self, name: str, sig: int) -> None:
        os.kill(self.procs[name].pid, sig)

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        where = self.ns.router if self.ns else None
        return subprocess.run([*(["ip", "netns", "exec", where] if where else []), *DNPG_BIN, *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)

    def link(self, agents: list[int], up: bool) -> None:
        for i in agents:
            self.ns.link(i, up)

    def stop(self) -> None:
        """Every process this run started, the router last; SIGKILL for what stays (and SIGCONT first)."""
        order = sorted(self.started, key=lambda p: p is self.procs.get("router"))
        for p in order:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                    p.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 15
        for p in order:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def wait(pred, timeout: float, what: str, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)
    return True


def done(c: Cluster) -> bool:
    return c.procs["coordinator"].poll() is not None and (c.run_dir / "summary.json").exists()
