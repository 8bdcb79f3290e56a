"""``dnpg logs decisions RUN_DIR``: what timing decided in a run (RUN_DIR/decisions.jsonl, dnpg.wire.decisions) with
the processes' kills, restarts, freezes and thaws (RUN_DIR/process_events.jsonl of ``dnpg run``), one line each in
round order: what ``dnpg sim --replay`` forces on its cores, and the coordinator's fault events around it."""
from __future__ import annotations

import json
from pathlib import Path

from dnpg.errors import UserError


def _lines(path: Path) -> list[dict]:
    out = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            e = json.loads(line)
        except ValueError:
            continue  # a torn last line (the process was killed while writing)
        if isinstance(e, dict):
            out.append(e)
    return out


def describe(e: dict) -> str:
    what = e.get("what")
    if what == "out":
        gone = e.get("agents", [])
        return f"from critic step {e['step']}: mixes out {', '.join(map(str, gone))}" if gone else \
            f"from critic step {e['step']}: mixes out nobody more"
    if what == "stop":
        return f"left the round at step {e['step']}" + (" (before its critic started)" if e["step"] < 0 else "")
    if what == "skip":
        return f"never got the RoundStarts of rounds {e['round']}..{e['until'] - 1}"
    if what == "resume":
        return f"its new process takes part from here, resumed from the checkpoint of round {e.get('ckpt', -1)}"
    if what == "round":
        return f"started with live {e['live']}, isolated {e.get('isolated', [])}"
    if what == "end":
        return f"ended with live {e['live']}, took the reports of {e['reported']}"
    if what == "rounds":
        return f"the run stops after {e['rounds']} rounds"
    if what == "stale":
        return "sampled with " + ", ".join(f"agent {i}'s theta of round {r}" for i, r in sorted(e["stale"].items()))
    if what == "event":
        rest = {k: v for k, v in e.items() if k not in ("who", "what", "round", "event", "at_s")}
        return f"{e.get('event')} {json.dumps(rest) if rest else ''}".strip() + f" (at {e.get('at_s', '?')} s)"
    return json.dumps({k: v for k, v in e.items() if k not in ("who", "round")})


def decisions_text(run_dir: Path, rounds: tuple[int, int | None] | None = None, agent: int | None = None) -> str:
    run_dir = Path(run_dir)
    if not (run_dir / "decisions.jsonl").is_file():
        raise UserError(f"{run_dir}: no decisions.jsonl (not a run directory, or a run of a dnpg that did not record "
                        "its decisions)")
    entries = _lines(run_dir / "decisions.jsonl")
    for p in _lines(run_dir / "process_events.jsonl"):
        entries.append({"who": p.get("process", "?"), "what": "process", "round": max(int(p.get("round", 0)), 0),
                        "event": p.get("event"), "pid": p.get("pid")})
    if rounds is not None:
        a, b = rounds
        entries = [e for e in entries if a <= e.get("round", 0) and (b is None or e.get("round", 0) <= b)]
    if agent is not None:
        entries = [e for e in entries if e.get("who") in (f"agent/{agent}", f"agent-{agent}")
                   or agent in e.get("agents", []) or str(agent) in e.get("stale", {})]
    forcing = sum(1 for e in entries if e.get("what") not in ("event", "process"))
    lines = [f"{run_dir}: {forcing} decisions ({len(entries) - forcing} events); replay: dnpg sim --replay {run_dir}",
             "", f"  {'round':>5}  {'who':<12} {'what':<8} detail"]
    for e in sorted(entries, key=lambda e: e.get("round", 0)):  # stable: the file's order within a round
        what = e.get("what")
        detail = f"{e.get('event')} (pid {e.get('pid')})" if what == "process" else describe(e)
        lines.append(f"  {e.get('round', '?'):>5}  {e.get('who', '?'):<12} {what:<8} {detail}")
    return "\n".join(lines)
