"""Figures, results.md and results.json of ``dnpg experiment paper`` (from the finished run directories).

Curves show the mean over seeds and a shaded band from the minimum to the maximum over seeds;
on a time axis, x is the mean over seeds of the wall time at which iteration k was reached.
"Time to 95%" is the first wall time at which J(theta(k)) >= J_c(0) + 0.95 (J_c(K) - J_c(0)),
the level of 95% of the centralized baseline's improvement on the same network and round count.
Orderings (|B| ablation, isolation) are computed from the measured final J, never assumed.
"""
from __future__ import annotations

import json
import statistics
from pathlib import Path

import numpy as np

from dnpg.experiments.plan import Config, Job, finished_summary
from dnpg.experiments.plot import DPI, RunData, load_run, require_matplotlib
from dnpg.store.rundir import atomic_write

BAND = "min-max over seeds"
POLICY_AGENTS = {"path-1-1": [1, 2, 3, 4, 5, 6], "path-3-2-1": [1, 3, 4, 6]}
SHORT = {"path-1-1": "1-1", "path-3-2-1": "3-2-1"}


def _runs(out: Path, configs: list[Config], jobs: list[Job]) -> dict[str, list[RunData]]:
    got: dict[str, list[RunData]] = {c.key: [] for c in configs}
    for j in jobs:
        d = out / j.rel
        if finished_summary(d, j) is not None:
            got[j.config.key].append(load_run(d, f"seed {j.seed}"))
    return got


def _stack(runs: list[RunData]):
    """(iterations, mean wall, J matrix seeds x points) over the common length of the J curves."""
    curves = [r.J_curve() for r in runs]
    n = min(len(c[0]) for c in curves)
    it = np.array(curves[0][0][:n])
    wall = np.array([c[1][:n] for c in curves]).mean(0)
    J = np.array([c[2][:n] for c in curves], dtype=float)
    return it, wall, J


def _grad_stack(runs: list[RunData]):
    """(iterations, mean wall, grad-norm matrix) on the iterations where every run has an exact grad norm."""
    per = []
    for r in runs:
        per.append({int(row["round"]) + 1: (float(row["wall_s"]), row["grad_norm"]) for row in r.rows
                    if row.get("grad_norm") is not None})
    common = sorted(set.intersection(*(set(p) for p in per))) if per else []
    if not common:
        return np.array([]), np.array([]), np.zeros((0, 0))
    wall = np.array([[p[k][0] for k in common] for p in per]).mean(0)
    G = np.array([[p[k][1] for k in common] for p in per], dtype=float)
    return np.array(common), wall, G


def _legend(fig, axes) -> None:
    """One legend for the figure, below the panels (never on top of a curve)."""
    seen: dict[str, object] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    if seen:
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncols=min(len(seen), 5), fontsize=9)


def _band(ax, x, M, colour, label, log=False):
    m = M.mean(0)
    ax.plot(x, m, color=colour, lw=1.3, label=f"{label} (n={M.shape[0]})", marker="o" if len(x) < 3 else None)
    if M.shape[0] > 1:
        ax.fill_between(x, M.min(0), M.max(0), color=colour, alpha=0.2, lw=0)
    if log:
        ax.set_yscale("log")


def threshold(central: list[RunData]) -> float | None:
    if not central:
        return None
    c = central[0]
    return c.J_initial + 0.95 * (c.summary["J_final"] - c.J_initial)


def time_to(run: RunData, level: float | None) -> tuple[float | None, int | None]:
    if level is None:
        return None, None
    for it, wall, J in zip(*run.J_curve()):
        if J >= level:
            return wall, it
    return None, None


def fwd_at(run: RunData, k: int) -> list[float] | None:
    """Forward probabilities of theta(k): row k-1; k = 0 from summary (baseline) or row 0 (DNPG: row 0 is
    theta(1) = theta(0) while actor.warmup >= 1, which the shipped scenarios have)."""
    if k == 0:
        init = (run.summary or {}).get("forward_prob_initial")
        if init:
            return list(init)
        return run.rows[0].get("forward_prob") or None
    by_round = {int(r["round"]): r for r in run.rows}
    row = by_round.get(k - 1)
    return (row.get("forward_prob") or None) if row else None


def _stats(xs: list[float]) -> dict | None:
    xs = [x for x in xs if x is not None]
    if not xs:
        return None
    return {"n": len(xs), "mean": statistics.fmean(xs), "median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def summarize(configs: list[Config], runs: dict[str, list[RunData]], rounds: int) -> list[dict]:
    rows = []
    for c in configs:
        rs = runs[c.key]
        central = runs[[k.key for k in configs if k.scenario == c.scenario and k.method == "central"][0]]
        level = threshold(central)
        t95 = [time_to(r, level) for r in rs]
        k_mid = min(1000, rounds)
        gaps_mid = []
        for r in rs:
            J0, Js = r.J_initial, r.J_star
            Jk = {it: J for it, _, J in zip(*r.J_curve())}.get(k_mid)
            gaps_mid.append((Js - Jk) / (Js - J0) if None not in (J0, Js, Jk) and Js != J0 else None)
        rows.append({
            "key": c.key, "network": SHORT.get(c.scenario, c.scenario), "scenario": c.scenario, "method": c.method,
            "label": c.label, "batch": c.batch, "isolate": list(c.isolate), "runs": len(rs),
            "seeds": [r.summary.get("seed") for r in rs], "rounds": rounds,
            "J_star": rs[0].J_star if rs else None,
            "J_final": [r.summary["J_final"] for r in rs], "gap": [r.summary["gap"] for r in rs],
            f"gap_at_{k_mid}": gaps_mid, "gap_at_round": k_mid,
            "J_95_level": level, "t95_s": [t for t, _ in t95], "k95": [k for _, k in t95],
            "wall_s": [r.summary["wall_s"] for r in rs],
            "s_per_iteration": [r.summary["wall_s"] / max(r.summary["rounds"], 1) for r in rs],
            "batch_used": [((r.config.get("actor") or {}).get("batch")) for r in rs],
        })
    return rows


# ---------------------------------------------------------------- figures

def fig_vs_central(plt, runs, dnpg: Config, central: Config, path: Path, explore: Config | None = None) -> bool:
    d, c = runs[dnpg.key], runs[central.key]
    e = runs[explore.key] if explore is not None else []
    if not d and not c and not e:
        return False
    fig, (aT, aG, aI) = plt.subplots(1, 3, figsize=(15, 4.6), dpi=DPI, layout="constrained")
    star = (d or c or e)[0].J_star
    for rs, colour, label in ((d, "C0", "DNPG (paper)"), (e, "C2", "DNPG + exploration"),
                              (c, "C3", "centralized exact PG")):
        if not rs:
            continue
        it, wall, J = _stack(rs)
        _band(aT, wall, J, colour, label)
        _band(aI, it, J, colour, label)
        git, gwall, G = _grad_stack(rs)
        if G.size:
            _band(aG, gwall, G, colour, label, log=True)
    for ax in (aT, aI):
        if star is not None:
            ax.axhline(star, color="k", ls="--", lw=1, label=f"J* = {star:.4f}")
        ax.set_ylabel("J(pi_theta(k))")
    aT.set(title="J vs running time", xlabel="wall time (s)")
    aI.set(title="J vs iteration", xlabel="iteration k")
    aG.set(title="||grad_theta J|| vs running time", xlabel="wall time (s)", ylabel="||grad J|| (log scale)")
    for ax in (aT, aG, aI):
        ax.grid(True, alpha=0.3)
    _legend(fig, (aI, aT, aG))
    fig.suptitle(f"Path network {SHORT[dnpg.scenario]}: DNPG vs centralized (mean, band = {BAND})")
    fig.savefig(path)
    plt.close(fig)
    return True


def fig_policy(plt, runs, dnpg: Config, central: Config, rounds: int, path: Path) -> bool:
    d, c = runs[dnpg.key], runs[central.key]
    if not d and not c:
        return False
    agents = POLICY_AGENTS.get(dnpg.scenario, [1])
    checkpoints = sorted({round(rounds * q / 4) for q in range(5)})
    cols = 3 if len(agents) > 4 else 2
    rows_n = -(-len(agents) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(5 * cols, 3.4 * rows_n), dpi=DPI, layout="constrained",
                             squeeze=False)
    starts = (d or c)[0].start_nodes()
    x = np.arange(len(checkpoints))
    w = 0.38
    for ax, a in zip(axes.flat, agents):
        for rs, off, colour, label in ((d, -w / 2, "C0", "DNPG"), (c, w / 2, "C3", "centralized")):
            vals = [[(fwd_at(r, k) or [np.nan] * a)[a - 1] for r in rs] for k in checkpoints] if rs else []
            if not vals:
                continue
            M = np.array(vals, dtype=float)
            mean = np.nanmean(M, 1)
            err = np.vstack([mean - np.nanmin(M, 1), np.nanmax(M, 1) - mean]) if M.shape[1] > 1 else None
            ax.bar(x + off, mean, w, yerr=err, capsize=3, color=colour, alpha=0.85, label=f"{label} (n={M.shape[1]})")
        where = f" at {starts[a - 1]}" if a - 1 < len(starts) else ""
        ax.set(title=f"agent {a}{where}", xticks=x, xticklabels=[str(k) for k in checkpoints], ylim=(0, 1.05),
               xlabel="iteration k", ylabel="P(move forward)")
        ax.grid(True, axis="y", alpha=0.3)
    _legend(fig, axes.flat[:1])
    for ax in list(axes.flat)[len(agents):]:
        ax.axis("off")
    fig.suptitle(f"Path network {SHORT[dnpg.scenario]}: forward-move probability 1 - pi_i(stay | s_0) "
                 f"(bar = mean, whisker = {BAND})")
    fig.savefig(path)
    plt.close(fig)
    return True


def fig_curves(plt, runs, groups: list[tuple[Config, str]], title: str, path: Path) -> bool:
    if not any(runs[c.key] for c, _ in groups):
        return False
    fig, (aJ, aG) = plt.subplots(1, 2, figsize=(13, 4.6), dpi=DPI, layout="constrained")
    star = None
    for n, (c, label) in enumerate(groups):
        rs = runs[c.key]
        if not rs:
            continue
        star = rs[0].J_star
        it, _, J = _stack(rs)
        _band(aJ, it, J, f"C{n}", label)
        git, _, G = _grad_stack(rs)
        if G.size:
            _band(aG, git, G, f"C{n}", label, log=True)
    if star is not None:
        aJ.axhline(star, color="k", ls="--", lw=1, label=f"J* = {star:.4f}")
    aJ.set(title="J vs iteration", xlabel="iteration k", ylabel="J(pi_theta(k))")
    aG.set(title="||grad_theta J|| vs iteration", xlabel="iteration k", ylabel="||grad J|| (log scale)")
    for ax in (aJ, aG):
        ax.grid(True, alpha=0.3)
    _legend(fig, (aJ, aG))
    fig.suptitle(f"{title} (mean, band = {BAND})")
    fig.savefig(path)
    plt.close(fig)
    return True


def figures(out: Path, configs: list[Config], runs, rounds: int) -> list[Path]:
    plt = require_matplotlib()
    by = {c.key: c for c in configs}
    fd = out / "figures"
    fd.mkdir(parents=True, exist_ok=True)
    made = []
    for net, p in (("1-1", "p11"), ("3-2-1", "p321")):
        d, c = by[f"{p}-dnpg"], by[f"{p}-central"]
        if fig_vs_central(plt, runs, d, c, fd / f"fig-{net}-dnpg-vs-central.png", by.get(f"{p}-explore")):
            made.append(fd / f"fig-{net}-dnpg-vs-central.png")
        if fig_policy(plt, runs, d, c, rounds, fd / f"fig-{net}-forward-prob.png"):
            made.append(fd / f"fig-{net}-forward-prob.png")
    for net, p, bs in (("1-1", "p11", (4, 6, 8)), ("3-2-1", "p321", (8, 10, 20))):
        groups = [(by[f"{p}-B{b}"], f"|B| = {b}") for b in bs]
        main = runs[f"{p}-dnpg"]
        b0 = main[0].config.get("actor", {}).get("batch") if main else None
        groups.append((by[f"{p}-dnpg"], f"|B| = {b0 if b0 else 'scenario'} (shipped)"))
        if fig_curves(plt, runs, groups, f"Path network {net}: |B| ablation", fd / f"fig-{net}-batch.png"):
            made.append(fd / f"fig-{net}-batch.png")
    groups = [(by["p321-dnpg"], "no isolation"), (by["p321-iso14"], "agents {1,4} isolated"),
              (by["p321-iso25"], "agents {2,5} isolated")]
    if fig_curves(plt, runs, groups, "Path network 3-2-1: isolated agents", fd / "fig-3-2-1-isolation.png"):
        made.append(fd / "fig-3-2-1-isolation.png")
    return made


def forward_summary(configs: list[Config], runs, rounds: int) -> dict:
    """Per network: mean |DNPG - centralized| forward probability (shown agents) at the first and last checkpoint."""
    out = {}
    for net, p in (("1-1", "p11"), ("3-2-1", "p321")):
        d, c = runs.get(f"{p}-dnpg") or [], runs.get(f"{p}-central") or []
        if not d or not c:
            continue
        agents = POLICY_AGENTS["path-1-1" if p == "p11" else "path-3-2-1"]

        def at(rs, k):
            vals = [fwd_at(r, k) for r in rs]
            vals = [v for v in vals if v]
            return [statistics.fmean(v[a - 1] for v in vals) for a in agents] if vals else None
        k0, kK = 0, rounds
        d0, dK, c0, cK = at(d, k0), at(d, kK), at(c, k0), at(c, kK)
        if None in (d0, dK, c0, cK):
            continue
        out[net] = {"agents": agents, "k_first": k0, "k_last": kK,
                    "first": statistics.fmean(abs(a - b) for a, b in zip(d0, c0)),
                    "last": statistics.fmean(abs(a - b) for a, b in zip(dK, cK)), "dnpg_last": dK, "central_last": cK}
    return out


def write_report(out: Path, configs: list[Config], jobs: list[Job], meta: dict) -> list[Path]:
    """Figures under out/figures, out/results.md and out/results.json from every finished run."""
    from dnpg.experiments import tables as tb
    runs = _runs(out, configs, jobs)
    K = meta["rounds"]
    rows = summarize(configs, runs, K)
    figs = figures(out, configs, runs, K)
    cl = tb.claims(rows, K)
    fwd = forward_summary(configs, runs, K)
    meta = {**meta, "finished": sum(len(v) for v in runs.values()), "planned": len(jobs)}
    atomic_write(out / "results.md", tb.markdown(meta, rows, cl, fwd, [f.name for f in figs], BAND))
    atomic_write(out / "results.json", json.dumps({"meta": meta, "band": BAND, "configs": rows, "claims": cl,
                                                   "forward_prob": fwd, "figures": [f.name for f in figs]},
                                                  indent=2, default=float) + "\n")
    return figs
