"""``dnpg logs info | echo | stats``: read a run's message log (RUN_DIR/messages.mcap, see dnpg.msglog.recorder).

* ``info RUN_DIR`` (like ``ros2 bag info``): file, size, duration, start/end, message count, then
  one line per key: type, count, bytes on the wire, encoding.
* ``echo RUN_DIR KEYEXPR`` (like ``ros2 topic echo``): one YAML document per message, ``---``
  between them. KEYEXPR is a Zenoh key expression (``*``, ``**``), absolute (``dnpg/v1/<run>/...``)
  or relative to the run (``agent/*/W/*``); ``KEYEXPR#rejected``: only the rejected messages. Arrays are cut at ``-l N`` entries (``--full``: all);
  a stored parameter vector is shown as ``data`` (flat, C order). ``--once``, ``--round A:B``
  (inclusive; ``A``, ``A:``, ``:B``), ``--agent I`` (sent by agent I or addressed to it: its
  reward), ``--field a.b`` (only that field).
* ``decisions RUN_DIR``: what timing decided in the run (RUN_DIR/decisions.jsonl: dnpg.msglog.timeline), with its
  processes' kills and restarts; ``--round``, ``--agent``.
* ``stats RUN_DIR``: per key and per sender: count, bytes, publish-to-log latency p50/p90/p99,
  rejected messages, missing W steps (expected from the run's topology schedule and isolation:
  every step at which the agent had a neighbour; without config.toml, gaps in each round's steps).

Every problem with the input (not a run directory, no log, a bad ``--round``) is a one-line
:class:`~dnpg.errors.UserError` (exit code 2).
"""
from __future__ import annotations

import json
import math
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import typer

from dnpg.errors import UserError
from dnpg.msglog.reader import LOG_NAME, PREFIX, RAW_ENCODING, Log, Rec, _open, human_bytes, natural  # noqa: F401
from dnpg.msglog.stats import stats_text

logs_app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                       help="Read a run's message log RUN_DIR/messages.mcap (info, echo, stats) and its decisions.")


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f UTC")


def _secs(ns: int) -> str:
    return f"{ns // 10**9}.{ns % 10**9:09d}"


# ---- info -----------------------------------------------------------------------------------
def info_text(lg: Log) -> str:
    st = lg.summary.statistics
    totals = lg.totals()
    run_meta = lg.meta.get("dnpg.run", {})
    json_ids = {c.id for c in lg.json_channels}
    n_msgs = sum(n for cid, n in st.channel_message_counts.items() if cid in json_ids)
    n_vec = st.message_count - n_msgs
    rejected = sum(t.get("rejected", 0) for t in totals.values())
    dur = (st.message_end_time - st.message_start_time) / 1e9 if st.message_count else 0.0
    mode = run_meta.get("mode", "?")
    rec = run_meta.get("record", "?")
    rec_txt = f"record {rec}" + (f", full vectors every {run_meta.get('every')} rounds" if rec == "sample" else "")
    lines = [
        f"File:       {lg.path} (mode {lg.path.stat().st_mode & 0o777:04o})",
        f"Size:       {human_bytes(lg.size)} ({lg.size} bytes)",
        f"Run:        {lg.run} ({mode}, {rec_txt})",
        f"Duration:   {dur:.3f} s",
        f"Start:      {_utc(st.message_start_time) if st.message_count else '-'}",
        f"End:        {_utc(st.message_end_time) if st.message_count else '-'}",
        f"Messages:   {n_msgs} ({rejected} rejected; {n_vec} stored vectors on raw channels)",
        f"Keys:       {len(totals)} under {lg.root}/",
    ]
    vec_fields: dict[str, set[str]] = {}
    for c in lg.channels.values():
        if c.message_encoding == RAW_ENCODING:
            vec_fields.setdefault(c.metadata.get("key", ""), set()).add(c.metadata.get("field", "?"))
    rows = []
    for key in sorted(totals, key=natural):
        t = totals[key]
        n_rej, b_rej = t.get("rejected", 0), t.get("rejected_bytes", 0)
        if t["count"] > n_rej:
            enc = "json"
            if t.get("stored"):
                enc += f" + {RAW_ENCODING} {','.join(sorted(vec_fields.get(key, ())))} ({t['stored']} vectors)"
            rows.append((lg.rel(key), f"dnpg.{t.get('kind') or '?'}", t["count"] - n_rej, t["bytes"] - b_rej, enc))
        if n_rej:
            rows.append((lg.rel(key) + "#rejected", "dnpg.rejected", n_rej, b_rej, "json"))
    w = max([len(r[0]) for r in rows] + [3])
    lines.append("")
    lines.append(f"  {'key':<{w}}  {'type':<14} {'count':>7} {'bytes':>11}  encoding")
    for key, typ, n, b, enc in rows:
        lines.append(f"  {key:<{w}}  {typ:<14} {n:>7} {human_bytes(b):>11}  {enc}")
    return "\n".join(lines)


# ---- echo -----------------------------------------------------------------------------------
_SAFE = re.compile(r"^[A-Za-z_][A-Za-z0-9_./\-]*$")
_RESERVED = {"true", "false", "null", "yes", "no", "on", "off", "y", "n", "~"}


def _scalar(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        return repr(v)
    s = str(v)
    return s if _SAFE.match(s) and s.lower() not in _RESERVED else json.dumps(s)


def _flow(lst, limit: int | None) -> str:
    items = list(lst) if limit is None else list(lst[:limit])
    parts = [_flow(x, limit) if isinstance(x, (list, tuple, np.ndarray)) else
             "{" + ", ".join(f"{k}: {_flow(v, limit) if isinstance(v, list) else _scalar(v)}" for k, v in x.items()) + "}"
             if isinstance(x, dict) else (_scalar(float(x)) if isinstance(x, np.floating) else _scalar(x)) for x in items]
    if limit is not None and len(lst) > limit:
        parts.append("'...'")
    return "[" + ", ".join(parts) + "]"


def to_yaml(obj, limit: int | None, indent: int = 0) -> list[str]:
    pad = " " * indent
    if isinstance(obj, dict):
        lines = []
        for k, v in obj.items():
            if isinstance(v, dict):
                if v:
                    lines.append(f"{pad}{k}:")
                    lines += to_yaml(v, limit, indent + 2)
                else:
                    lines.append(f"{pad}{k}: {{}}")
            elif isinstance(v, (list, tuple, np.ndarray)):
                lines.append(f"{pad}{k}: {_flow(v, limit)}")
            else:
                lines.append(f"{pad}{k}: {_scalar(v)}")
        return lines
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [pad + _flow(obj, limit)]
    return [pad + _scalar(obj)]


def echo_doc(lg: Log, r: Rec) -> dict:
    """The message as echo shows it: where and when, then the message's own fields."""
    doc = dict(r.doc)
    out: dict = {"key": r.key, "log_time": _Raw(_secs(r.log_ns)), "publish_time": _Raw(_secs(r.pub_ns)),
                 "bytes": doc.pop("wire_bytes", None)}
    if r.kind == "rejected":
        out["rejected"] = doc.pop("reason", "?")
        out.update(doc)
        return out
    for k in ("kind", "sender", "round", "step", "seq"):
        if k in doc:
            out[k] = doc.pop(k)
    tail = {k: doc.pop(k) for k in ("v", "run") if k in doc}
    for k, v in doc.items():
        if isinstance(v, dict) and k in r.vectors:
            v = {**v, "data": r.vectors[k]}
        out[k] = v
    out.update(tail)
    return out


class _Raw(str):
    """A string printed as is (timestamps: seconds.nanoseconds)."""


def parse_rounds(text: str | None) -> tuple[int, int | None] | None:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d*)\s*(?::\s*(\d*)\s*)?", text)
    if not m or (m.group(1) == "" and (m.group(2) in (None, ""))):
        raise UserError(f"--round {text!r}: expected A:B, A:, :B or A (round numbers >= 0)")
    a = int(m.group(1)) if m.group(1) else 0
    if m.group(2) is None:
        b = a if m.group(1) else None
    else:
        b = int(m.group(2)) if m.group(2) else None
    if b is not None and b < a:
        raise UserError(f"--round {text}: the range is empty ({a} > {b})")
    return a, b


def _for_agent(lg: Log, r: Rec, i: int) -> bool:
    rel = lg.rel(r.key)
    return (r.header.get("sender") == f"agent/{i}" or rel.startswith(f"agent/{i}/")
            or rel == f"env/reward/{i}")


def _get_field(d: dict, path: list[str]):
    cur = d
    for p in path:
        if isinstance(cur, dict) and p in cur:
            cur = cur[p]
        elif isinstance(cur, (list, np.ndarray)) and p.lstrip("-").isdigit() and -len(cur) <= int(p) < len(cur):
            cur = cur[int(p)]
        else:
            raise KeyError(p)
    return cur


def echo_lines(lg: Log, keyexpr: str, limit: int | None = 10, once: bool = False, rounds: str | None = None,
               agent: int | None = None, field_path: str | None = None) -> Iterator[str]:
    expr = keyexpr if keyexpr.startswith(PREFIX + "/") else f"{lg.root}/{keyexpr.lstrip('/')}"
    rng = parse_rounds(rounds)
    if agent is not None and agent < 1:
        raise UserError(f"--agent {agent}: agents are numbered from 1")
    if not lg.topics_for(expr, vectors=False):
        keys = ", ".join(lg.rel(k) for k in lg.keys()[:12])
        raise UserError(f"no key in {lg.path} matches {keyexpr!r} (keys: {keys}{', ...' if len(lg.keys()) > 12 else ''})")
    fpath = field_path.split(".") if field_path else None
    shown = had_field = 0
    for r in lg.records(expr, vectors=True):
        h = r.header
        if rng is not None:
            k = h.get("round")
            if not isinstance(k, int) or k < rng[0] or (rng[1] is not None and k > rng[1]):
                continue
        if agent is not None and not _for_agent(lg, r, agent):
            continue
        doc = echo_doc(lg, r)
        if fpath is not None:
            try:
                val = _get_field(doc, fpath)
            except KeyError:
                continue
            had_field += 1
            body = to_yaml(val, limit)
        else:
            body = _yaml_doc(doc, limit)
        yield "\n".join(body)
        yield "---"
        shown += 1
        if once:
            break
    if fpath is not None and not had_field and shown == 0:
        raise UserError(f"--field {field_path}: no message on {keyexpr!r} (after the filters) has this field")


def _yaml_doc(doc: dict, limit: int | None) -> list[str]:
    lines = []
    for k, v in doc.items():
        if isinstance(v, _Raw):
            lines.append(f"{k}: {v}")
        else:
            lines += to_yaml({k: v}, limit)
    return lines


# ---- commands -------------------------------------------------------------------------------
@logs_app.command("info")
def info(run_dir: Path = typer.Argument(..., help="run directory (or a .mcap file)")):
    """Summary of the message log, like `ros2 bag info`: file, size, duration, counts, one line per key."""
    with _open(run_dir) as lg:
        typer.echo(info_text(lg))


@logs_app.command("echo")
def echo(run_dir: Path = typer.Argument(..., help="run directory (or a .mcap file)"),
         keyexpr: str = typer.Argument(..., help="key expression, absolute or relative to the run: agent/*/W/*, clock/**"),
         length: int = typer.Option(10, "-l", "--length", min=0, help="show at most N entries of every array"),
         full: bool = typer.Option(False, "--full", help="show whole arrays"),
         once: bool = typer.Option(False, "--once", help="only the first matching message"),
         rounds: Optional[str] = typer.Option(None, "--round", help="rounds A:B (inclusive), A:, :B or A"),
         agent: Optional[int] = typer.Option(None, "--agent", help="messages sent by agent I or addressed to it"),
         field_: Optional[str] = typer.Option(None, "--field", help="show only this field, e.g. W.norm")):
    """Print logged messages as YAML, like `ros2 topic echo`, '---' between messages."""
    with _open(run_dir) as lg:
        for chunk in echo_lines(lg, keyexpr, None if full else length, once, rounds, agent, field_):
            typer.echo(chunk)


@logs_app.command("stats")
def stats(run_dir: Path = typer.Argument(..., help="run directory (or a .mcap file)")):
    """Per key and per sender: count, bytes, latency percentiles, rejected messages, missing W steps."""
    with _open(run_dir) as lg:
        typer.echo(stats_text(lg))


@logs_app.command("decisions")
def decisions(run_dir: Path = typer.Argument(..., help="run directory"),
              rounds: Optional[str] = typer.Option(None, "--round", help="rounds A:B (inclusive), A:, :B or A"),
              agent: Optional[int] = typer.Option(None, "--agent", help="decisions of or about agent I")):
    """What timing decided in the run (decisions.jsonl) and its processes' faults, in round order."""
    from dnpg.msglog.timeline import decisions_text
    typer.echo(decisions_text(run_dir, parse_rounds(rounds), agent))


def register(app: typer.Typer) -> None:
    app.add_typer(logs_app, name="logs")
