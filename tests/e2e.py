"""Helpers for end-to-end tests: run the real CLI, wait on conditions, kill every PID."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from dnpg.net.transport import wait_until

ROOT = Path(__file__).resolve().parent.parent
DNPG = [sys.executable, "-m", "dnpg.cli"]


def dnpg(*args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run([*DNPG, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"dnpg {' '.join(args)} exited {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


def start(*args: str, env: dict | None = None) -> subprocess.Popen:
    """``dnpg ARGS`` in the background; ``env``: extra environment variables (e.g. DNPG_TEST_CHANNEL=1)."""
    return subprocess.Popen([*DNPG, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=None if env is None else {**os.environ, **env})


def wait_for(pred, timeout: float, what: str, interval: float = 0.05) -> None:
    """Poll ``pred`` until true; fail the test after ``timeout`` s (dnpg.transport.wait_until)."""
    try:
        wait_until(pred, timeout, interval=interval, what=what)
    except TimeoutError as e:
        raise AssertionError(str(e)) from None


def metrics_rows(run_dir: Path) -> int:
    try:
        return sum(1 for line in open(run_dir / "metrics.jsonl") if line.strip())
    except OSError:
        return 0


def pids(run_dir: Path) -> list[int]:
    try:
        return [p["pid"] for p in json.loads((run_dir / "processes.json").read_text())]
    except (OSError, ValueError):
        return []


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def kill_all(run_dir: Path, *procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    for pid in pids(run_dir):
        if alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
