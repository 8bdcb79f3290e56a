"""``dnpg export tensorboard RUN_DIR``: the metrics of a run as TensorBoard event files, written by tensorboardX.

One scalar event per metric and row, at ``step`` = the round and ``wall_time`` = the run's start (config.toml's
mtime) + the row's ``wall_s``. tensorboardX is the optional extra ``dnpg[tensorboard]``: without it the command
is one line and exit 2.
"""
from __future__ import annotations

import json
import secrets
from pathlib import Path

from dnpg.errors import UserError

MISSING = "dnpg export tensorboard needs tensorboardX: pip install 'dnpg[tensorboard]'"


def row_scalars(row: dict, J_star: float | None) -> dict[str, float]:
    """The scalars of one metrics row: J (and J*, the Monte Carlo half-width), the critic and actor measures,
    the live count, stalls, rejected messages and each agent's start-node forward probability."""
    out: dict[str, float] = {}
    for key, tag in (("J", "J/J"), ("J_half_width", "J/mc_half_width"), ("consensus_error", "critic/consensus_error"),
                     ("td_error", "critic/td_error"), ("grad_norm", "actor/grad_norm"), ("round_s", "time/round_s"),
                     ("stall_s", "time/stall_s")):
        if isinstance(row.get(key), (int, float)):
            out[tag] = float(row[key])
    if J_star is not None:
        out["J/J_star"] = float(J_star)
    out["faults/live_agents"] = float(len(row.get("live") or []))
    out["faults/isolated_agents"] = float(len(row.get("isolated") or []))
    out["faults/rejected_messages"] = float(sum((row.get("rejected") or {}).values()))
    for i, p in enumerate(row.get("forward_prob") or [], start=1):
        if isinstance(p, (int, float)):
            out[f"forward_prob/agent_{i}"] = float(p)
    return out


def export(run_dir: Path, out: Path | None = None) -> Path:
    """Write RUN_DIR's metrics.jsonl to OUT (default RUN_DIR/tensorboard) as one event file; returns its path."""
    run_dir = Path(run_dir)
    metrics = run_dir / "metrics.jsonl"
    if not metrics.is_file() or not (run_dir / "config.toml").is_file():
        raise UserError(f"{run_dir}: not a run directory (no config.toml and metrics.jsonl)")
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise UserError(MISSING) from None
    rows = []
    for n, line in enumerate(metrics.read_text().splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError:
                raise UserError(f"{metrics}: line {n} is not JSON") from None
    J_star = None
    for name, key in (("summary.json", "J_star"), ("status.json", "J_star")):
        try:
            J_star = J_star if J_star is not None else json.loads((run_dir / name).read_text()).get(key)
        except (OSError, ValueError):
            pass
    out = Path(out) if out is not None else run_dir / "tensorboard"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create it ({e.strerror})") from None
    t0 = (run_dir / "config.toml").stat().st_mtime  # the run directory was made when the run started
    suffix = f".{secrets.token_hex(4)}.dnpg"  # events.out.tfevents.<time>.<host><suffix>: finds this export's file
    try:
        writer = SummaryWriter(str(out), filename_suffix=suffix)
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there ({e.strerror})") from None
    try:
        for r in rows:
            wall, step = t0 + float(r.get("wall_s") or 0.0), int(r["round"])
            for tag, v in row_scalars(r, J_star).items():
                writer.add_scalar(tag, v, step, walltime=wall)
    finally:
        writer.close()
    (path,) = out.glob(f"events.out.tfevents.*{suffix}")
    return path
