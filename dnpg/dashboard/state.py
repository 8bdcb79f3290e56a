"""What the dashboard shows, read from a run directory (read-only) and aggregated for the page.

:class:`RunView` follows a run directory as it grows: new rows of metrics.jsonl (read from the last byte
offset, complete lines only), status.json (written live by the coordinator), summary.json (at the end),
processes.json (PIDs) and process_events.jsonl (kills, restarts and exits seen by the supervising ``dnpg run``).
:meth:`RunView.poll` returns what changed since the last call, :meth:`RunView.snapshot` everything (a new
browser). Only the fields named in ``ROW_FIELDS`` leave the server: no row carries a reward, and the dashboard
never opens ``secrets/``, the checkpoints or the message log.

The communication graph of a round comes from the run's own schedule (``topologies.schedule``:
``Schedule.weights_at`` with the round's isolated agents and, as the agents do, every edge to an agent out of the
round moved to the diagonals): one matrix per phase of the schedule's period.
"""
from __future__ import annotations

import json
import os
import signal
import statistics
from pathlib import Path

import psutil

from dnpg.errors import UserError

ROW_FIELDS = ("round", "wall_s", "J", "J_half_width", "grad_norm", "consensus_error", "td_error", "forward_prob",
              "live", "isolated", "round_s", "stall_s", "resumed", "rejected")
STATUS_FIELDS = ("round", "rows", "rounds", "finished", "last_J", "J_star", "alive", "live", "isolated", "resends",
                 "max_stall_s")
SERVICES = ("router", "coordinator", "envserver", "recorder")  # the service list (kill / restart: the first three)
_SIGNALS = {int(s): s.name for s in signal.Signals}
STALL_S = 0.5  # a row whose stall_s (beyond the median of the previous 20 rounds) reaches this is a stall event


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


GONE = (None, psutil.STATUS_ZOMBIE, psutil.STATUS_DEAD)  # pid_state of a process that is no more
STOPPED = (psutil.STATUS_STOPPED, psutil.STATUS_TRACING_STOP)  # SIGSTOP, a debugger


def pid_state(pid: int | None) -> str | None:
    """psutil's status of the process (running, sleeping, stopped, zombie, ...), None if there is no such process."""
    if not pid:
        return None
    try:
        return psutil.Process(pid).status()
    except psutil.Error:
        return None


def agent_states(n: int, status: dict | None, procs: list[dict] | None, last_row: dict | None,
                 finished: bool, proc_state=pid_state) -> list[dict]:
    """live / isolated / joining / frozen / dead per agent.

    A finished run (or one without processes.json, ``dnpg sim``): the last row says (live, isolated or dead).
    A running one: no process (or a zombie) = dead; a stopped process (SIGSTOP) = frozen; otherwise isolated or
    live from status.json, joining while the coordinator has no token of it or has it alive but not yet in the
    round's live set (a restarted agent rejoins at the next round boundary)."""
    out = []
    current = {}
    for p in procs or []:
        if p.get("role") == "agent" and p.get("current", True):
            current[int(p["id"])] = p["pid"]
    st = status or {}
    for i in range(1, n + 1):
        pid = current.get(i)
        if finished or procs is None:
            row = last_row or {}
            state = "isolated" if i in (row.get("isolated") or []) else "live" if i in (row.get("live") or []) else \
                "dead" if row else "unknown"
        else:
            ps = proc_state(pid)
            if ps in GONE:
                state = "dead"
            elif ps in STOPPED:
                state = "frozen"
            elif st and i not in st.get("alive", [i]):
                state = "joining"  # no liveliness token (yet): starting, or hung past its lease
            elif i in st.get("isolated", []):
                state = "isolated"
            elif i in st.get("live", []) or not st:
                state = "live"
            else:
                state = "joining"
        out.append({"id": i, "state": state, "pid": pid})
    return out


def round_graph(schedule, n: int, T_c: int, k: int, live: list[int], isolated: list[int]) -> dict:
    """The mixing matrices of round ``k``: for every phase of the schedule, ``Schedule.weights_at`` with the
    isolated agents cut and the edges to agents not live in the round given up (their weight on the diagonals,
    as agent.core does); the phase of the round's first consensus step is ``k * T_c mod period``."""
    out = set(range(1, n + 1)) - set(live)
    missing = frozenset((min(i, j), max(i, j)) for j in out for i in range(1, n + 1) if i != j)
    phases = []
    for p in range(schedule.period):
        W = schedule.weights_at(p, frozenset(isolated), missing)
        edges = [[i + 1, j + 1, float(W[i, j])] for i in range(n) for j in range(i + 1, n) if W[i, j] > 0.0]
        phases.append({"edges": edges, "self": [float(W[i, i]) for i in range(n)],
                       "schedule_edges": sorted([list(e) for e in schedule.graphs[p].edges])})
    return {"round": k, "period": schedule.period, "phase0": (max(k, 0) * T_c) % schedule.period, "T_c": T_c,
            "phases": phases}


def timeline(coord_events: list[dict], process_events: list[dict], rows: list[dict]) -> list[dict]:
    """Every fault event, by round: the coordinator's (dead, rejoins, resumed, isolated, healed, resend, control
    requests), the supervisor's (kill, restart, exited) and stalls (rows whose stall_s >= STALL_S)."""
    out = []
    for e in coord_events:
        what = ", ".join(map(str, e.get("agents", []))) if e.get("agents") else ""
        extra = f" until round {e['until']}" if e.get("until") is not None else ""
        out.append({"round": e.get("round"), "event": e.get("event"), "who": f"agents {what}" if what else "",
                    "detail": extra.strip(), "source": "coordinator"})
    for e in process_events:
        status = e.get("status")
        if isinstance(status, int) and status < 0 and -status in _SIGNALS:
            status = f"{status} ({_SIGNALS[-status]})"
        detail = f"pid {e.get('pid')}" + (f", exit status {status}" if status is not None else "")
        out.append({"round": e.get("round"), "event": e.get("event"), "who": e.get("process", ""), "detail": detail,
                    "source": "dnpg run"})
    for r in rows:
        if (r.get("stall_s") or 0.0) >= STALL_S:
            out.append({"round": r["round"], "event": "stall", "who": "",
                        "detail": f"{r['stall_s']:.2f} s beyond the median round", "source": "metrics"})
    return sorted(out, key=lambda e: (e["round"] if isinstance(e["round"], int) else -1))


class RunView:
    """A run directory, followed incrementally (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir() or not (self.path / "config.toml").is_file() \
                or not (self.path / "metrics.jsonl").is_file():
            raise UserError(f"{self.path}: not a run directory (no config.toml and metrics.jsonl)")
        from dnpg.model.config import load_scenario
        from dnpg.model.problem import Problem
        sc = load_scenario(self.path / "config.toml")
        self.problem = Problem(sc)
        self.schedule = self.problem.schedule
        self.n, self.T_c, self.name = sc.n_agents, sc.critic.T_c, sc.name
        self.run = (_read_json(self.path / "run.json") or {}).get("run", "")
        self.controls = (self.path / "processes.json").is_file() or (self.path / "run.json").is_file()
        self.offset = 0
        self.rows: list[dict] = []
        self.rejected: dict[str, dict[str, int]] = {}  # agent -> reason -> count (the agents' counters, cumulative)
        self.coord_events: dict[tuple, dict] = {}  # status.json keeps the last 20: collected as they pass
        self.status: dict | None = None
        self.summary: dict | None = None
        self.procs: list[dict] | None = None
        self.process_events: list[dict] = []
        self._mtimes: dict[str, tuple[int, int, int]] = {}
        self._last: str | None = None

    # ---- reading ------------------------------------------------------------------------------
    def _changed(self, name: str) -> bool:
        try:
            st = os.stat(self.path / name)
            m = (st.st_mtime_ns, st.st_size, st.st_ino)  # coarse clocks: a rewrite in the same tick still counts
        except OSError:
            return False
        if self._mtimes.get(name) == m:
            return False
        self._mtimes[name] = m
        return True

    def _new_rows(self) -> list[dict]:
        try:
            with open(self.path / "metrics.jsonl", "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return []
        end = data.rfind(b"\n") + 1  # complete lines only: a row being appended is read next time
        self.offset += end
        rows = []
        for line in data[:end].splitlines():
            if not line.strip():
                continue
            try:
                raw = json.loads(line)
            except ValueError:
                continue
            for agent, counts in (raw.get("rejected_by_agent") or {}).items():
                self.rejected[str(agent)] = dict(counts)
            rows.append({k: raw.get(k) for k in ROW_FIELDS})
        self.rows += rows
        return rows

    def _add_events(self, events) -> None:
        for e in events or []:
            key = (e.get("round"), e.get("event"), tuple(e.get("agents", [])), e.get("at_s"))
            self.coord_events.setdefault(key, e)

    def poll(self) -> dict | None:
        """What changed since the last call (new rows, and the rest of the state if it changed), or None."""
        rows = self._new_rows()
        if self._changed("status.json"):
            self.status = _read_json(self.path / "status.json") or self.status
            self._add_events((self.status or {}).get("events"))
        if self._changed("summary.json"):
            self.summary = _read_json(self.path / "summary.json")
            self._add_events((self.summary or {}).get("faults"))
            self.process_events = (self.summary or {}).get("process_events") or self.process_events
        if self._changed("processes.json"):
            self.procs = _read_json(self.path / "processes.json") or self.procs
        if self._changed("process_events.jsonl") and not (self.summary or {}).get("process_events"):
            try:
                lines = (self.path / "process_events.jsonl").read_text().splitlines()
                self.process_events = [json.loads(x) for x in lines if x.strip().endswith("}")]
            except (OSError, ValueError):
                pass
        state = self.state()
        text = json.dumps(state, sort_keys=True)
        if not rows and text == self._last:
            return None
        self._last = text
        return {"rows": rows, **state}

    # ---- what the page gets -----------------------------------------------------------------------
    def finished(self) -> bool:
        return self.summary is not None

    def state(self) -> dict:
        st = {k: (self.status or {}).get(k) for k in STATUS_FIELDS}
        last = self.rows[-1] if self.rows else None
        if st["J_star"] is None and self.summary:
            st["J_star"] = self.summary.get("J_star")
        agents = agent_states(self.n, self.status, self.procs, last, self.finished())
        k = st["round"] if st["round"] is not None else (last["round"] if last else 0)
        if self.finished() and last is not None:
            k = last["round"]
        live = st["live"] if st["live"] is not None and not self.finished() else (last or {}).get("live")
        iso = st["isolated"] if st["isolated"] is not None and not self.finished() else (last or {}).get("isolated")
        services = {}
        for p in self.procs or []:
            if p.get("role") in SERVICES and p.get("current", True):
                ps = pid_state(p["pid"])
                services[p["role"]] = "up" if ps not in GONE else "down"
        durations = [r["round_s"] for r in self.rows[-50:] if r.get("round_s")]
        ev = next((r for r in reversed(self.rows) if r.get("J") is not None), None)
        return {
            # the last J with its 95% Monte Carlo half-width (0: exact): what the page shows where there is no J*
            "last_eval": {"round": ev["round"], "J": ev["J"], "half_width": ev.get("J_half_width") or 0.0}
            if ev else None,
            "run": self.run, "scenario": self.name, "n": self.n, "T_c": self.T_c, "status": st,
            "finished": self.finished(), "controls": self.controls and not self.finished(),
            "agents": agents, "live_count": sum(1 for a in agents if a["state"] in ("live", "isolated")),
            "graph": round_graph(self.schedule, self.n, self.T_c, k, live or [], iso or []),
            "timeline": timeline(list(self.coord_events.values()), self.process_events, self.rows),
            "rejected_by_agent": dict(sorted(self.rejected.items(), key=lambda kv: int(kv[0]))),
            "services": services, "median_round_s": statistics.median(durations) if durations else None,
            "summary": {k: self.summary.get(k) for k in ("rounds", "J_initial", "J_final", "J_star", "gap", "wall_s")}
            if self.summary else None,
        }

    def snapshot(self) -> dict:
        return {"rows": list(self.rows), **self.state()}
