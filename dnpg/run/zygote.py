"""``dnpg run``'s children forked from a warm template: shared pages instead of N copies of the libraries.

The launcher (``dnpg run``) imports what every role needs -- numpy, numba and the compiled kernels (their machine
code), pydantic, msgpack, mcap, the model, the wire, the cores -- builds the run's Problem once, calls
``gc.freeze()`` (the collector never writes to what the template made, so those pages stay shared) and forks each
agent, the envserver, the coordinator and the recorder from itself. (No role imports torch: its numerics are the
kernels.) The child runs its role's command and opens its own Zenoh session: the template never imports Zenoh
(a process with a Zenoh session must not fork), which :func:`fork_role` checks. The router is started with
``subprocess`` as before (it needs none of this). ``DNPG_FORK=0`` starts every child with
``subprocess`` instead. ``dnpg experiment`` forks its runs the same way (its template: :func:`warm` without a
problem).

:class:`Forked` is the part of ``subprocess.Popen`` the supervisor uses (poll, wait, signals), for a forked child.
"""
from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Callable

FORK_ENV = "DNPG_FORK"
ENV_PACKAGES = ("pettingzoo", "gymnasium", "mpe2", "dnpg.envs.pettingzoo")  # never in the template (agents fork from it)
_command: Callable[[list[str]], int] | None = None  # runs one dnpg command in a child: set by dnpg.cli


def set_command(run_command: Callable[[list[str]], int]) -> None:
    global _command
    _command = run_command


def enabled() -> bool:
    return _command is not None and os.environ.get(FORK_ENV, "1") != "0" and hasattr(os, "fork")


class Forked:
    """A forked child, with the ``subprocess.Popen`` methods the supervisor calls."""

    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: it is gone, its status unknown
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.005)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def warm(problem=None) -> None:
    """Import what the roles need (not Zenoh), keep ``problem`` for the children's load_run, freeze the heap."""
    import mcap.writer  # noqa: F401  (the recorder)
    import msgpack  # noqa: F401
    import numpy  # noqa: F401
    import pydantic  # noqa: F401

    from dnpg.kernels.warm import warm as warm_kernels
    from dnpg.model.probe import fingerprint
    warm_kernels()  # the compiled kernels: every child inherits the machine code
    fingerprint()  # ... and the numerics fingerprint it computes with them (the same CPU, the same bits)
    import agent.core  # noqa: F401
    import coordinator.core  # noqa: F401
    import dnpg.msglog.recorder  # noqa: F401
    import dnpg.store.checkpoint  # noqa: F401
    import dnpg.store.summary  # noqa: F401
    import envserver.core  # noqa: F401
    from dnpg.net import process  # Zenoh-free: the process mains' common start
    if problem is not None:
        process.preload(problem)
    gc.collect()
    gc.freeze()


def _name(title: str) -> None:
    """The thread name ps, top and /proc/PID/comm show (15 bytes): a forked child keeps the launcher's command line."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(15, title.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def fork_role(role: str, args: list[str], log_path: Path, env: dict[str, str],
              sigint: Callable | int = signal.SIG_DFL) -> Forked:
    """Fork a child that runs ``dnpg ROLE ARGS`` with stdout and stderr appended to ``log_path``, in its own session.
    ``sigint``: the child's SIGINT handler until its command sets its own (a role's shell does; ``dnpg sim`` keeps
    Python's, ``signal.default_int_handler``)."""
    if "zenoh" in sys.modules:
        raise RuntimeError("dnpg run imported zenoh: it must not fork (start children with subprocess)")
    loaded = [m for m in ENV_PACKAGES if m in sys.modules]
    if loaded:  # the agents would inherit them: only the envserver builds the env (dnpg.envs)
        raise RuntimeError(f"dnpg run imported {', '.join(loaded)}: the template of every role must not load an env")
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid:
        return Forked(pid)
    code = 1
    try:  # the child: never returns into the launcher's code
        os.setsid()
        signal.signal(signal.SIGINT, sigint)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        os.environ.clear()
        os.environ.update(env)
        sys.stdout.reconfigure(line_buffering=True)
        sys.stderr.reconfigure(line_buffering=True)
        _name(f"dnpg {role}-{args[args.index('--id') + 1] if '--id' in args else 0}")
        import logging
        logging.getLogger().handlers.clear()  # the role sets up its own
        code = _command([role, *args])
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    except BaseException:  # noqa: BLE001 - a crash of the child is its log's business, never the launcher's
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code if isinstance(code, int) else 1)
