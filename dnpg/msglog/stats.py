"""``dnpg logs stats``: per key and per sender counts, bytes, publish-to-log latency, rejected messages and the
W steps missing against the run's topology schedule, isolation and live sets (see dnpg.logs)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dnpg.msglog.reader import Log, human_bytes, natural


def _pct(lat: list[float]) -> tuple[str, str, str]:
    if not lat:
        return "-", "-", "-"
    p = np.percentile(np.asarray(lat), [50, 90, 99])
    return tuple(f"{x:.3f}" for x in p)  # type: ignore[return-value]


def expected_W_steps(run_dir: Path, rounds: dict[int, tuple[frozenset, bool, frozenset | None]]):
    """{agent: set of (round, step)} each agent must publish W at (None: no usable config.toml): every step of a
    round it was live in to its end at which a neighbour of the step was too (``rounds``: round -> (isolated, final,
    live to the round's end; None: every agent)). A step whose only neighbour was dead, or of an agent that died in
    the round, is not expected."""
    cfg = run_dir / "config.toml"
    if not cfg.is_file():
        return None
    try:
        from dnpg.model.config import load_scenario
        from dnpg.model.problem import Problem
        problem = Problem(load_scenario(cfg))
        sched, T_c = problem.schedule, problem.scenario.critic.T_c
    except Exception:
        return None
    out: dict[int, set] = {i: set() for i in range(1, problem.n + 1)}
    graphs: dict = {}
    for k, (iso, final, live) in rounds.items():
        if final:
            continue
        live = frozenset(out) if live is None else live
        for t in range(T_c):
            tau = k * T_c + t
            ck = (tau % sched.period, iso)
            g = graphs.get(ck)
            if g is None:
                g = graphs[ck] = sched.graph_at(tau, iso)
            for i in live:
                if i not in iso and i in out and any(j in live for j in g.neighbours(i)):
                    out[i].add((k, t))
    return out


def stats_text(lg: Log) -> str:
    from collections import Counter, defaultdict
    per_key = defaultdict(lambda: {"count": 0, "bytes": 0, "lat": [], "rejected": 0})
    per_sender = defaultdict(lambda: {"count": 0, "bytes": 0, "lat": [], "rejected": 0})
    reasons: Counter = Counter()
    rounds: dict[int, tuple[frozenset, bool, frozenset | None]] = {}
    died: dict[int, frozenset] = {}  # round -> the live set of its last Live message
    seen_W: dict[int, set] = defaultdict(set)
    from dnpg.wire import routes
    keys = routes.Keys(lg.run)
    for r in lg.records(vectors=False):
        rel = lg.rel(r.key)
        parts = rel.split("/")
        if len(parts) == 4 and parts[0] == "agent" and parts[2] == "W":  # one row for W_i of every phase
            rel = f"agent/{parts[1]}/W/*"
        if r.kind == "rejected":
            want = routes.expected(keys, r.key)  # rejected messages are counted for the key's publisher
            sender = want[1] if want else "(unknown key)"
        else:
            sender = r.doc.get("sender", "?")
        lat_ms = (r.log_ns - r.pub_ns) / 1e6
        for agg in (per_key[rel], per_sender[sender]):
            agg["count"] += 1
            agg["bytes"] += int(r.doc.get("wire_bytes", 0))
            if r.kind == "rejected":
                agg["rejected"] += 1
            else:
                agg["lat"].append(lat_ms)
        if r.kind == "rejected":
            reasons[r.doc.get("reason", "?")] += 1
        elif r.kind == "round" and r.doc["round"] not in rounds:  # the first: a resent one has the smaller live set
            rounds[r.doc["round"]] = (frozenset(r.doc.get("isolated", [])), bool(r.doc.get("final")),
                                      frozenset(r.doc["live"]) if "live" in r.doc else None)
        elif r.kind == "live":
            died[r.doc["round"]] = died.get(r.doc["round"], frozenset(r.doc.get("live", []))) & frozenset(r.doc.get("live", []))
        elif r.kind == "W":
            seen_W[int(parts[1])].add((r.doc["round"], r.doc["step"]))
    for k, live in died.items():
        if k in rounds and rounds[k][2] is not None:
            rounds[k] = (rounds[k][0], rounds[k][1], rounds[k][2] & live)
    expected = expected_W_steps(lg.run_dir, rounds)
    missing: dict[int, list] = {}
    how = "expected from the topology schedule in config.toml and the live sets (a step whose only neighbour was dead: none)"
    if expected is None:
        how = "gaps in each round's step sequence (no config.toml)"
        for i, seen in seen_W.items():
            by_round: dict[int, set] = defaultdict(set)
            for k, t in seen:
                by_round[k].add(t)
            missing[i] = sorted((k, t) for k, ts in by_round.items() for t in range(max(ts) + 1) if t not in ts)
    else:
        for i, exp in expected.items():
            missing[i] = sorted(exp - seen_W.get(i, set()))
            per_sender[f"agent/{i}"]  # an agent that sent nothing still gets a line
    meta = lg.meta.get("dnpg.run", {})
    lines = [f"{lg.path}: {sum(a['count'] for a in per_key.values())} messages, run {lg.run} "
             f"({meta.get('mode', '?')})",
             f"latency = log_time - publish_time, ms; publish_time: {meta.get('publish_time', '?')}",
             f"missing = W steps not in the log, {how}"]

    def table(title: str, rows: dict, miss_of) -> None:
        w = max([len(k) for k in rows] + [len(title)])
        lines.append("")
        lines.append(f"  {title:<{w}} {'count':>7} {'bytes':>11} {'p50':>8} {'p90':>8} {'p99':>8} {'rejected':>9} "
                     f"{'missing':>8}")
        for name in sorted(rows, key=natural):
            a = rows[name]
            p50, p90, p99 = _pct(a["lat"])
            m = miss_of(name)
            lines.append(f"  {name:<{w}} {a['count']:>7} {human_bytes(a['bytes']):>11} {p50:>8} {p90:>8} {p99:>8} "
                         f"{a['rejected']:>9} {'-' if m is None else m:>8}")

    def key_missing(rel: str):
        p = rel.split("/")
        return len(missing.get(int(p[1]), [])) if p[:1] == ["agent"] and p[2:] == ["W", "*"] else None

    def sender_missing(name: str):
        p = name.split("/")
        return len(missing.get(int(p[1]), [])) if len(p) == 2 and p[0] == "agent" and p[1].isdigit() else None

    table("key", per_key, key_missing)
    table("sender", per_sender, sender_missing)
    if reasons:
        lines.append("")
        lines.append("rejected by reason: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())))
    gaps = {i: m for i, m in missing.items() if m}
    if gaps:
        lines.append("")
        for i in sorted(gaps):
            shown = ", ".join(f"r{k}/t{t}" for k, t in gaps[i][:8])
            lines.append(f"missing W of agent {i}: {len(gaps[i])} steps: {shown}{', ...' if len(gaps[i]) > 8 else ''}")
    return "\n".join(lines)
