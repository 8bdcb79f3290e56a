"""``dnpg sim --replay RUN_DIR``: a run's scenario again in one process, with the decisions timing made in the run.

The run's directory holds what its cores decided by timing (RUN_DIR/decisions.jsonl, dnpg.wire.decisions). The
replay is ``dnpg sim`` (dnpg.run.serial) with those decisions handed to the same cores: the coordinator starts every
round with the run's live and isolated sets and takes the reports the run took, the envserver uses the thetas the
run's used, each agent mixes out the neighbours it mixed out at each step, leaves a round where it left it, and
resumes -- from its own replayed checkpoint -- where its restarted process did. Its result is compared with the run:
the sha256 digests of every theta_i and W_i (summary.json), J and the consensus error of every round (metrics.jsonl)
and, from the message log (RUN_DIR/messages.mcap), the xxh3-128 of every per-step W_i(t) and the digests of every
report. A difference is reported as the first one in (round, step, agent) order: the agent, round and critic step it
came from.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from dnpg.errors import UserError
from dnpg.wire import protocol as pr
from dnpg.wire.decisions import Decisions


class Replay:
    """What the serial runner needs for a replay: the decisions, the checkpoints agents resume from (as the replay
    writes them), and what it computed (per-step W digests, report digests) for the comparison."""

    def __init__(self, problem, run: str, decisions: Decisions):
        self.problem, self.run, self.decisions = problem, run, decisions
        self.need = decisions.checkpoints_needed()
        self.ckpts: dict[tuple[int, int], dict] = {}
        self.W: dict[tuple[int, int, int], str] = {}        # (agent, round, step) -> xxh3-128 of W_i(t)
        self.reports: dict[tuple[int, int], tuple[str, str]] = {}  # (agent, round) -> (theta, W) digests
        self.notes: list[str] = []
        self.stalled: int | None = None

    def checkpoint(self, i: int, state: dict) -> None:
        key = (i, int(state["round"]))
        if key in self.need:
            self.ckpts[key] = {**state, "decisions": [dict(e) for e in state.get("decisions", [])]}

    def resumed(self, i: int, k: int):
        """The core agent i's restarted process is at round k (None: it was not restarted there)."""
        c = self.decisions.resume(i, k)
        if c is None:
            return None
        from agent.core import AgentCore
        core = AgentCore(self.problem, i, self.run, self.decisions)
        if c >= 0:
            state = self.ckpts.get((i, c))
            if state is None:
                self.notes.append(f"agent {i} resumed in round {k} from its checkpoint of round {c}, which the replay "
                                  "never wrote")
            else:
                core.restore(state)
        return core

    def tap(self, key: str, payload) -> None:
        msg = pr.decode(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else payload
        kind = msg.kind
        if kind == "W":
            at = (int(msg.sender[6:]), msg.round, msg.step)
            if at not in self.W:
                self.W[at] = pr.W_summary(msg.W.data)[1]
        elif kind == "report":
            self.reports.setdefault((int(msg.sender[6:]), msg.round), (msg.theta_digest, msg.W_digest))


# ---- loading a run ---------------------------------------------------------------------------------
def load(run_dir: Path, scenario: Path | None = None, overrides: list[str] | None = None):
    """(problem, run summary, run rows, decisions) of a finished run; bad input is one line (UserError)."""
    from dnpg.envs.probe import resolve
    from dnpg.model.config import load_scenario
    from dnpg.model.problem import Problem
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"--replay {run_dir}: not a run directory")
    for name in ("config.toml", "metrics.jsonl"):
        if not (run_dir / name).is_file():
            raise UserError(f"--replay {run_dir}: not a run directory (no {name})")
    if not (run_dir / "summary.json").is_file():
        raise UserError(f"--replay {run_dir}: the run has not finished (no summary.json)")
    if not (run_dir / "decisions.jsonl").is_file():
        raise UserError(f"--replay {run_dir}: no decisions.jsonl (a run of a dnpg that did not record its decisions)")
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
        sc = load_scenario(run_dir / "config.toml")
    except (ValueError, OSError) as e:
        raise UserError(f"--replay {run_dir}: unreadable run files ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(summary, dict) or "digests" not in summary or "rounds" not in summary:
        raise UserError(f"--replay {run_dir}: summary.json is not a run's summary")
    if scenario is not None:
        mine = load_scenario(scenario, overrides or [])
        if mine.model_dump() != sc.model_dump():
            raise UserError(f"--replay {run_dir}: a run of another scenario ({sc.name}, seed {sc.train.seed}) than "
                            f"{scenario}{' with the --set given' if overrides else ''}; leave SCENARIO out to replay it")
    elif overrides:
        raise UserError("--set: a replay runs the run's own scenario (RUN_DIR/config.toml)")
    problem = Problem(resolve(sc, in_process=True))
    _ = problem.d, problem.schedule
    try:
        decisions = Decisions.parse((run_dir / "decisions.jsonl").read_text(), problem.n, sc.critic.T_c,
                                    int(summary["rounds"]))
    except (ValueError, KeyError, TypeError, IndexError) as e:
        raise UserError(f"--replay {run_dir}: decisions.jsonl: {e}") from None
    return problem, summary, rows, decisions


def logged(run_dir: Path, rounds: int, T_c: int):
    """The run's per-step W digests and report digests from its message log (None: no log). The first of each
    (agent, round, step) counts, as it did for the run's receivers; a message for a round or step the run never had
    is left out: the log holds whatever was put on the run's keys, a hostile message every receiver rejected too
    (a Report of round 10^6, say)."""
    if not (Path(run_dir) / "messages.mcap").is_file():
        return None
    from dnpg.msglog.reader import Log
    W: dict[tuple[int, int, int], str] = {}
    reports: dict[tuple[int, int], tuple[str, str]] = {}
    with Log(run_dir) as lg:
        for r in lg.records(vectors=False):
            d = r.doc
            sender = str(d.get("sender", ""))
            if not sender.startswith("agent/") or not sender[6:].isdigit():
                continue
            i, k = int(sender[6:]), d.get("round")
            if type(k) is not int or not 0 <= k < rounds:
                continue
            if r.kind == "W" and isinstance(d.get("W"), dict) and "xxh3_128" in d["W"] \
                    and type(d.get("step")) is int and 0 <= d["step"] < T_c:
                W.setdefault((i, d["round"], d["step"]), d["W"]["xxh3_128"])
            elif r.kind == "report":
                reports.setdefault((i, d["round"]), (d.get("theta_digest"), d.get("W_digest")))
    return W, reports


# ---- the comparison --------------------------------------------------------------------------------
def compare(run_dir: Path, summary: dict, rows: list[dict], got: dict, got_rows: list[dict], rp: Replay,
            T_c: int) -> dict:
    run_d = {str(k): v for k, v in summary["digests"].items()}
    rep_d = {str(k): v for k, v in got["digests"].items()}
    differ = sorted((k for k in run_d.keys() | rep_d.keys() if run_d.get(k) != rep_d.get(k)), key=int)
    same_digests = not differ
    J_run = {r["round"]: (r.get("J"), r.get("consensus_error")) for r in rows}
    J_rep = {r["round"]: (r.get("J"), r.get("consensus_error")) for r in got_rows}
    J_bad = sorted(k for k in J_run.keys() | J_rep.keys() if not _same(J_run.get(k, "absent"), J_rep.get(k, "absent")))
    first = None
    log = logged(run_dir, int(summary["rounds"]), T_c)
    W_count = missing = 0
    if log is not None:
        W_run, rep_run = log
        items = [((k, t, i), "W", d) for (i, k, t), d in W_run.items()]
        items += [((k, T_c, i), "report", d) for (i, k), d in rep_run.items()]
        for (k, t, i), what, d in sorted(items):
            mine = rp.W.get((i, k, t)) if what == "W" else rp.reports.get((i, k))
            W_count += what == "W"
            if mine is None:
                missing += 1
            if mine != d and first is None:
                first = {"agent": i, "round": k, "step": t, "critic_step": t - 1 if what == "W" else T_c - 1,
                         "what": f"W_{i}({t})" if what == "W" else f"agent {i}'s report of round {k}",
                         "run": d if what == "W" else list(d), "replay": mine if what == "W" or mine is None else list(mine)}
    if first is None and J_bad:
        first = {"round": J_bad[0], "what": f"(J, consensus error) of round {J_bad[0]}", "run": J_run.get(J_bad[0]),
                 "replay": J_rep.get(J_bad[0])}
    if first is None and not same_digests:
        first = {"agent": int(differ[0]), "what": "the final digests", "run": run_d.get(differ[0]),
                 "replay": rep_d.get(differ[0])}
    equal = same_digests and not J_bad and first is None and rp.stalled is None
    return {"run": summary.get("run"), "mode": summary.get("mode"), "rounds": summary["rounds"],
            "agents": len(summary["digests"]), "decisions": rp.decisions.count(), "equal": equal,
            "digests_equal": same_digests, "digests_differ": differ, "J_rounds": len(J_run), "J_differ": J_bad[:20],
            "W_compared": W_count, "logged_missing_in_replay": missing, "message_log": log is not None,
            "first_difference": first, "stalled_in_round": rp.stalled, "notes": rp.notes}


def _same(a, b) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def replay_run(run_dir: Path, out: Path | None, scenario: Path | None = None, overrides: list[str] | None = None,
               progress: bool = True) -> dict:
    from dnpg.run.serial import run_serial
    problem, summary, rows, decisions = load(run_dir, scenario, overrides)
    out = Path(out) if out is not None else Path(run_dir) / "replay"
    if out.resolve() == Path(run_dir).resolve():
        raise UserError("--out: the replay needs a directory of its own, not the run's")
    run = str(summary.get("run") or "replay")
    rp = Replay(problem, run, decisions)
    got = run_serial(problem, out, run=run, progress=progress, replay=rp)
    got_rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    report = compare(Path(run_dir), summary, rows, got, got_rows, rp, problem.scenario.critic.T_c)
    (out / "replay.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def verdict(report: dict) -> list[str]:
    """What ``dnpg sim --replay`` prints."""
    dec = ", ".join(f"{k} {v}" for k, v in sorted(report["decisions"].items())) or "none"
    head = (f"replay of {report['run']} ({report['mode']}, {report['rounds']} rounds, {report['agents']} agents; "
            f"decisions: {dec}): ")
    W = (f"{report['W_compared']} per-step W_i(t) of the message log" if report["message_log"]
         else "no message log (per-step W not compared)")
    if report["equal"]:
        return [head + "equal to the run", f"  theta_i and W_i of {report['agents']} agents, J and the consensus error of "
                f"{report['J_rounds']} rounds, {W}: the same bits"]
    f = report["first_difference"] or {}
    where = ", ".join(f"{k.replace('_', ' ')} {f[k]}" for k in ("agent", "round", "critic_step") if f.get(k) is not None)
    lines = [head + "differs from the run",
             f"  first difference: {where}: {f.get('what', '?')} is {f.get('run')} in the run, {f.get('replay')} "
             f"in the replay"]
    if report["stalled_in_round"] is not None:
        lines.append(f"  the replay stalled in round {report['stalled_in_round']}")
    lines += [f"  note: {n}" for n in report["notes"]]
    return lines
