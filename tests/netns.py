"""Linux network namespaces for the tests and the nemesis (bench/chaos.py): a router namespace and one per agent,
each agent joined to the router's by a veth pair with private /30 addresses (10.231.<i>.1 router side, 10.231.<i>.2
agent side) that exist only inside namespaces made here (names unique per run; ``delete`` removes them all). An
agent's link can be taken down and up (``link``): a real partition."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DNPG_BIN = [sys.executable, "-m", "dnpg.cli"]


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"dnpgp{uuid.uuid4().hex[:8]}"
    p = ip("netns", "add", probe, check=False)
    if p.returncode != 0:
        return f"`ip netns add` not permitted here: {p.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


class Namespaces:
    """The router namespace and N agent namespaces, each agent linked to the router by a veth pair."""

    def __init__(self, n: int):
        self.tag = f"dn{uuid.uuid4().hex[:6]}"
        self.router = f"{self.tag}r"
        self.agents = {i: f"{self.tag}a{i}" for i in range(1, n + 1)}
        self.made: list[str] = []

    def router_addr(self, i: int) -> str:
        return f"10.231.{i}.1"

    def agent_link(self, i: int) -> str:
        return f"{self.tag}y{i}"

    def create(self) -> None:
        for ns in [self.router, *self.agents.values()]:
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for i, ns in self.agents.items():
            x, y = f"{self.tag}x{i}", self.agent_link(i)
            ip("link", "add", x, "netns", self.router, "type", "veth", "peer", "name", y, "netns", ns)
            ip("-n", self.router, "addr", "add", f"{self.router_addr(i)}/30", "dev", x)
            ip("-n", ns, "addr", "add", f"10.231.{i}.2/30", "dev", y)
            ip("-n", self.router, "link", "set", x, "up")
            ip("-n", ns, "link", "set", y, "up")

    def delete(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            ip("netns", "del", ns, check=False)

    def run_in(self, ns: str, args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as f:
            return subprocess.Popen(["ip", "netns", "exec", ns, *DNPG_BIN, *args], cwd=ROOT, stdout=f,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def link(self, i: int, up: bool) -> None:
        """Agent i's veth end up or down (down: agent i is cut off from the router and everyone)."""
        ip("-n", self.agents[i], "link", "set", self.agent_link(i), "up" if up else "down")
