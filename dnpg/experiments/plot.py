"""``dnpg plot RUN_DIR... [--out FILE.png]``: the learning curves of one or several run directories.

Panels: J versus round and versus wall time (the scenario's J* dashed), ||grad_theta J|| (log
scale), the consensus error of the critics, and the forward-move probability 1 - pi_i(stay | s_0)
of every agent at its start node. Several runs overlay in one colour each, with a legend (label =
run directory name or ``--label``). matplotlib (the ``plot`` extra) is imported only when drawing.

Row k of metrics.jsonl holds J(theta(k+1)) (the policy after k+1 updates), so iteration k+1 is
plotted at x = k+1 and iteration 0 (summary.json's J_initial) at x = 0, wall time 0.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import typer

from dnpg.errors import UserError

FIGSIZE, DPI = (15.0, 8.5), 100  # 1500 x 850 pixels


@dataclass
class RunData:
    """One run directory, read: its metrics rows as columns and its summary (if it finished)."""

    path: Path
    label: str
    summary: dict | None
    rows: list[dict]
    config: dict = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.summary is not None and self.summary.get("J_final") is not None

    @property
    def J_star(self) -> float | None:
        if self.summary is not None and self.summary.get("J_star") is not None:
            return self.summary["J_star"]
        return None

    @property
    def J_initial(self) -> float | None:
        return None if self.summary is None else self.summary.get("J_initial")

    @property
    def mode(self) -> str:
        if self.summary is not None:
            return self.summary.get("mode", "?")
        return "baseline" if all(r.get("consensus_error") is None for r in self.rows) else "dnpg"

    def iterations(self) -> list[int]:
        """x of each row: the number of updates behind its J (row k -> k + 1)."""
        return [int(r["round"]) + 1 for r in self.rows]

    def column(self, key: str) -> list[float | None]:
        return [r.get(key) for r in self.rows]

    def J_curve(self) -> tuple[list[int], list[float], list[float]]:
        """(iteration, wall_s, J) with iteration 0 = J_initial at time 0 when the summary has it."""
        it, wall, J = self.iterations(), [float(r["wall_s"]) for r in self.rows], self.column("J")
        pts = [(a, b, c) for a, b, c in zip(it, wall, J) if c is not None]
        if self.J_initial is not None:
            pts.insert(0, (0, 0.0, self.J_initial))
        return [p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts]

    def forward_probs(self) -> list[list[float]]:
        """Per row, the per-agent forward probabilities (empty list where missing)."""
        return [list(r.get("forward_prob") or []) for r in self.rows]

    def start_nodes(self) -> list[str]:
        return list(self.config.get("env", {}).get("starts", []))


def load_run(path: str | Path, label: str | None = None) -> RunData:
    """Read a run directory; anything that is not one is a one-line UserError."""
    p = Path(path)
    metrics = p / "metrics.jsonl"
    if not p.is_dir():
        raise UserError(f"{p}: not a run directory (no such directory)")
    if not metrics.is_file():
        raise UserError(f"{p}: not a run directory (no metrics.jsonl)")
    rows: list[dict] = []
    try:
        with open(metrics) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    raise UserError(f"{metrics}: line {n} is not JSON") from None
                if not isinstance(row, dict) or "round" not in row or "wall_s" not in row:
                    raise UserError(f"{metrics}: line {n} is not a metrics row (needs round, wall_s)")
                rows.append(row)
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{metrics}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    if not rows:
        raise UserError(f"{metrics}: no rows yet (empty metrics)")
    summary = None
    if (p / "summary.json").is_file():
        try:
            summary = json.loads((p / "summary.json").read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            raise UserError(f"{p / 'summary.json'}: not valid JSON") from None
        if not isinstance(summary, dict):
            raise UserError(f"{p / 'summary.json'}: not a summary object")
    config: dict = {}
    if (p / "config.toml").is_file():
        import tomllib
        try:
            config = tomllib.loads((p / "config.toml").read_text())
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
            config = {}
    return RunData(p, label or p.resolve().name, summary, rows, config)


def require_matplotlib():
    try:
        import matplotlib
    except ImportError:
        raise UserError("plotting needs matplotlib: pip install 'dnpg[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _positive(xs, ys):
    pts = [(x, y) for x, y in zip(xs, ys) if y is not None and isinstance(y, (int, float)) and y > 0
           and math.isfinite(y)]
    return [p[0] for p in pts], [p[1] for p in pts]


def plot_runs(runs: list[RunData], out: Path, title: str | None = None) -> Path:
    """Draw the five panels for ``runs`` into ``out`` (PNG: 1500 x 850 px)."""
    plt = require_matplotlib()
    fig = draw_runs(runs, title)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def draw_runs(runs: list[RunData], title: str | None = None):
    """The matplotlib figure: axes J/iteration, J/time, grad norm, consensus, forward prob., legend."""
    plt = require_matplotlib()
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, dpi=DPI, layout="constrained")
    (aJ, aT, aG), (aC, aF, aL) = axes
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", ":", "-."]
    stars = {r.J_star for r in runs if r.J_star is not None}
    many = len(runs) > 1
    for n, run in enumerate(runs):
        c = colours[n % len(colours)]
        it, wall, J = run.J_curve()
        aJ.plot(it, J, color=c, lw=1.2, label=run.label)
        aT.plot(wall, J, color=c, lw=1.2)
        gx, gy = _positive(run.iterations(), run.column("grad_norm"))
        aG.plot(gx, gy, color=c, lw=1.0, marker="." if len(gx) < 50 else None)
        cx, cy = _positive(run.iterations(), run.column("consensus_error"))
        if cx:
            aC.plot(cx, cy, color=c, lw=1.0)
        fwd, starts = run.forward_probs(), run.start_nodes()
        n_agents = max((len(f) for f in fwd), default=0)
        x = run.iterations()
        for i in range(n_agents):
            xs = [a for a, f in zip(x, fwd) if len(f) > i]
            ys = [f[i] for f in fwd if len(f) > i]
            where = f" ({starts[i]})" if i < len(starts) else ""
            if many:  # colour = run, line style = agent
                aF.plot(xs, ys, color=c, ls=styles[i % len(styles)], lw=0.9, alpha=0.8)
            else:
                aF.plot(xs, ys, color=colours[i % len(colours)], lw=1.0, label=f"agent {i + 1}{where}")
    for s in sorted(stars):
        for ax in (aJ, aT):
            ax.axhline(s, color="k", ls="--", lw=1.0, label=f"J* = {s:.4f}" if ax is aJ else None)
    aJ.set(title="Objective J vs iteration", xlabel="iteration k (policy updates)", ylabel="J(pi_theta(k))")
    aT.set(title="Objective J vs running time", xlabel="wall time (s)", ylabel="J(pi_theta(k))")
    aG.set(title="Policy gradient norm (exact)", xlabel="iteration k", ylabel="||grad_theta J|| (log scale)",
           yscale="log")
    aC.set(title="Critic consensus error", xlabel="iteration k",
           ylabel="RMS ||W_i - mean W|| (log scale)", yscale="log")
    if not any(aC.get_lines()):
        aC.text(0.5, 0.5, "no critic (centralized baseline)", ha="center", va="center", transform=aC.transAxes)
    aF.set(title="Forward-move probability at the start node", xlabel="iteration k",
           ylabel="1 - pi_i(stay | s_0)", ylim=(-0.02, 1.02))
    if not many and aF.get_lines():
        aF.legend(fontsize=8, loc="lower right")
    for ax in (aJ, aT, aG, aC, aF):
        ax.grid(True, alpha=0.3)
    aL.axis("off")
    handles, labels = aJ.get_legend_handles_labels()
    n_fwd = max((len(f) for r in runs for f in r.forward_probs()), default=0)
    if many and n_fwd:  # line styles of the forward-probability panel
        from matplotlib.lines import Line2D
        for i in range(min(len(styles), n_fwd)):
            handles.append(Line2D([], [], color="grey", ls=styles[i]))
            labels.append("forward prob., agent " + ", ".join(str(a + 1) for a in range(i, n_fwd, len(styles))))
    aL.legend(handles, labels, loc="center", fontsize=9, frameon=False, title="runs")
    fig.suptitle(title or ("dnpg: " + ", ".join(r.label for r in runs))[:150])
    return fig


def plot_command(run_dirs: List[Path] = typer.Argument(..., help="one or more run directories"),
                 out: Optional[Path] = typer.Option(None, "--out", help="image file (default: RUN_DIR/plot.png for "
                                                    "one run, ./plot.png for several)"),
                 label: Optional[List[str]] = typer.Option(None, "--label", help="legend label per run, in order "
                                                           "(repeatable; default: the run directory's name)"),
                 title: Optional[str] = typer.Option(None, "--title", help="figure title")):
    """Plot J (vs iteration and wall time), ||grad J||, consensus error and forward probabilities of runs."""
    labels = list(label or [])
    if len(labels) > len(run_dirs):
        raise UserError(f"--label given {len(labels)} times for {len(run_dirs)} run directories")
    runs = [load_run(p, labels[n] if n < len(labels) else None) for n, p in enumerate(run_dirs)]
    dest = out or (run_dirs[0] / "plot.png" if len(run_dirs) == 1 else Path("plot.png"))
    if dest.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise UserError(f"--out {dest}: the file name must end in .png, .pdf or .svg")
    if dest.is_dir():
        raise UserError(f"--out {dest}: is a directory")
    plot_runs(runs, dest, title)
    typer.echo(f"plot: {dest}")


def register(app: typer.Typer) -> None:
    app.command("plot")(plot_command)
