"""results.md / results.json of ``dnpg experiment paper``: the table and the paper's claims, as measured."""
from __future__ import annotations

import statistics


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def _f(x, fmt="{:.5f}"):
    return "—" if x is None else fmt.format(x)


def _range(xs, fmt):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "—"
    if len(xs) == 1:
        return fmt.format(xs[0])
    return f"{fmt.format(statistics.median(xs))} [{fmt.format(min(xs))}, {fmt.format(max(xs))}]"


def _cell(text: str) -> str:
    """A markdown table cell: a literal | (as in |B|) would end the cell."""
    return text.replace("|", "\\|")


def table(rows: list[dict]) -> list[str]:
    k_mid = rows[0]["gap_at_round"] if rows else 1000
    head = ("| network | configuration | runs | final J: mean [min, max] | gap to J*: median [min, max] | "
            f"gap at k={k_mid}: median | time to 95% of centralized improvement: median [min, max] (reached) | "
            "iteration reaching it: median | s per iteration: median |")
    out = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for r in rows:
        Jf = [x for x in r["J_final"] if x is not None]
        Jtxt = "—" if not Jf else (f"{statistics.fmean(Jf):.5f}" + (f" [{min(Jf):.5f}, {max(Jf):.5f}]" if len(Jf) > 1 else ""))
        reached = sum(t is not None for t in r["t95_s"])
        t95 = _range(r["t95_s"], "{:.1f} s") + f" ({reached}/{r['runs']})"
        out.append(f"| {r['network']} | {_cell(r['label'])} | {r['runs']} | {Jtxt} | {_range(r['gap'], '{:.2%}')} | "
                   f"{_f(_med(r[f'gap_at_{k_mid}']), '{:.2%}')} | {t95} | {_f(_med(r['k95']), '{:.0f}')} | "
                   f"{_f(_med(r['s_per_iteration']), '{:.4f} s')} |")
    return out


def _order(rows: list[dict], keys: list[str], names: list[str]) -> dict:
    """Measured ordering by mean final J (higher is better), with whether seed ranges overlap."""
    by = {r["key"]: r for r in rows}
    items = []
    for k, n in zip(keys, names):
        Jf = [x for x in by[k]["J_final"] if x is not None] if k in by else []
        if Jf:
            items.append({"config": n, "mean_J_final": statistics.fmean(Jf), "min": min(Jf), "max": max(Jf),
                          "runs": len(Jf), "median_gap": _med(by[k]["gap"])})
    ranked = sorted(items, key=lambda d: -d["mean_J_final"])
    overl = any(a["min"] <= b["max"] and b["min"] <= a["max"] for i, a in enumerate(items) for b in items[i + 1:])
    return {"best_to_worst": [d["config"] for d in ranked], "items": items, "seed_ranges_overlap": overl,
            "complete": len(items) == len(keys)}


def claims(rows: list[dict], rounds: int) -> dict:
    by = {r["key"]: r for r in rows}
    out = {}
    for net, p in (("1-1", "p11"), ("3-2-1", "p321")):
        d, c, e = by.get(f"{p}-dnpg"), by.get(f"{p}-central"), by.get(f"{p}-explore")
        if not d or not c:
            continue
        out[f"near_centralized_{net}"] = {
            "dnpg_median_gap": _med(d["gap"]), "central_gap": _med(c["gap"]),
            "explore_median_gap": _med(e["gap"]) if e else None,
            "explore_worst_gap": max((g for g in e["gap"] if g is not None), default=None) if e else None,
            "dnpg_worst_gap": max((g for g in d["gap"] if g is not None), default=None),
            "dnpg_mean_J_final": _mean(d["J_final"]), "central_J_final": _med(c["J_final"]),
            "target_median_gap_le_5pct": (_med(d["gap"]) is not None and _med(d["gap"]) <= 0.05),
            "dnpg_runs": d["runs"]}
        out[f"time_per_iteration_{net}"] = {
            "dnpg_s": _med(d["s_per_iteration"]), "central_s": _med(c["s_per_iteration"]),
            "dnpg_faster_per_iteration": (None if _med(d["s_per_iteration"]) is None or _med(c["s_per_iteration"]) is None
                                          else _med(d["s_per_iteration"]) < _med(c["s_per_iteration"]))}
        out[f"time_to_95pct_{net}"] = {"dnpg_median_s": _med(d["t95_s"]), "central_s": _med(c["t95_s"]),
                                       "dnpg_reached": sum(t is not None for t in d["t95_s"]), "dnpg_runs": d["runs"]}
    out["batch_1-1"] = _order(rows, ["p11-B4", "p11-B6", "p11-B8"], ["|B|=4", "|B|=6", "|B|=8"])
    out["batch_3-2-1"] = _order(rows, ["p321-B8", "p321-B10", "p321-B20"], ["|B|=8", "|B|=10", "|B|=20"])
    out["isolation_3-2-1"] = _order(rows, ["p321-dnpg", "p321-iso14", "p321-iso25"], ["none", "{1,4}", "{2,5}"])
    for k, want in (("batch_1-1", ["|B|=8", "|B|=6", "|B|=4"]), ("batch_3-2-1", ["|B|=20", "|B|=10", "|B|=8"]),
                    ("isolation_3-2-1", ["none", "{1,4}", "{2,5}"])):
        out[k]["paper_order"] = want
        out[k]["matches_paper"] = out[k]["complete"] and out[k]["best_to_worst"] == want
    return out


def _claim_lines(cl: dict, fwd: dict) -> list[str]:
    L = []
    for net in ("1-1", "3-2-1"):
        a, t, s = cl.get(f"near_centralized_{net}"), cl.get(f"time_to_95pct_{net}"), cl.get(f"time_per_iteration_{net}")
        if not a:
            continue
        L.append(f"* **{net}, DNPG ends close to the centralized value**: DNPG median gap {_f(a['dnpg_median_gap'], '{:.2%}')} "
                 f"(mean final J {_f(a['dnpg_mean_J_final'])}, {a['dnpg_runs']} runs) vs centralized gap "
                 f"{_f(a['central_gap'], '{:.2%}')} (J {_f(a['central_J_final'])}); target median gap <= 5%: "
                 f"**{'met' if a['target_median_gap_le_5pct'] else 'not met'}**. Worst seed: "
                 f"{_f(a['dnpg_worst_gap'], '{:.2%}')}; the exploring DNPG (docs/learning.md): median "
                 f"{_f(a['explore_median_gap'], '{:.2%}')}, worst {_f(a['explore_worst_gap'], '{:.2%}')}.")
        L.append(f"* **{net}, DNPG is faster per iteration**: {_f(s['dnpg_s'], '{:.4f}')} s/iteration (DNPG) vs "
                 f"{_f(s['central_s'], '{:.4f}')} s (centralized): **{'yes' if s['dnpg_faster_per_iteration'] else 'no'}**. "
                 f"Time to 95% of the centralized improvement: DNPG median {_f(t['dnpg_median_s'], '{:.1f} s')} "
                 f"({t['dnpg_reached']}/{t['dnpg_runs']} runs reach it), centralized {_f(t['central_s'], '{:.1f} s')}.")
        f = fwd.get(net)
        if f:
            L.append(f"* **{net}, forward probabilities approach the centralized ones**: mean |DNPG - centralized| over "
                     f"agents {f['agents']} is {f['first']:.3f} at iteration {f['k_first']} and {f['last']:.3f} at "
                     f"iteration {f['k_last']}; DNPG's at k={f['k_last']}: {', '.join(f'{x:.3f}' for x in f['dnpg_last'])} "
                     f"(centralized {', '.join(f'{x:.3f}' for x in f['central_last'])}).")
    for k, what in (("batch_1-1", "1-1, larger |B| is better"), ("batch_3-2-1", "3-2-1, larger |B| is better"),
                    ("isolation_3-2-1", "3-2-1, isolating {2,5} hurts more than {1,4}")):
        o = cl[k]
        nums = "; ".join(f"{i['config']}: mean final J {i['mean_J_final']:.5f} [{i['min']:.5f}, {i['max']:.5f}], "
                         f"median gap {_f(i['median_gap'], '{:.2%}')} (n={i['runs']})" for i in o["items"])
        verdict = "incomplete" if not o["complete"] else ("not reproduced" if not o["matches_paper"] else
                                                         "same order as the paper, but within the seed spread"
                                                         if o["seed_ranges_overlap"] else "reproduced")
        L.append(f"* **{what}**: measured order best to worst {' > '.join(o['best_to_worst']) or '—'} "
                 f"(paper: {' > '.join(o['paper_order'])}): **{verdict}**"
                 + (" (the min-max ranges over seeds overlap)" if o["seed_ranges_overlap"] else "") + f". {nums}.")
    return L


def markdown(meta: dict, rows: list[dict], cl: dict, fwd: dict, figs: list[str], band: str) -> str:
    L = ["# dnpg experiment paper — results", "",
         f"Command: `{meta['command']}` (commit {meta.get('commit') or '?'}); rounds K = {meta['rounds']}, seeds "
         f"0..{meta['seeds'] - 1} ({meta['seeds']}), {'dnpg run (distributed)' if meta['distributed'] else 'dnpg sim (serial)'}"
         f", --jobs {meta['jobs']}; wall time of the invocation that ran the runs {meta['wall_s']:.0f} s"
         + (" (report only: nothing was run)" if meta.get("report_only") else "")
         + (f"; report regenerated with `{meta['report_command']}`" if meta.get("report_command") else "") + ".",
         f"Runs finished: {meta['finished']}/{meta['planned']}" + (f"; failed: {len(meta['failed'])}" if meta.get("failed") else "")
         + ". The centralized baseline is deterministic (one run per network).", "",
         f"Figures: mean over seeds, band = {band}. Gap = (J* - J_final)/(J* - J_initial). Time to 95% = first wall "
         "time with J >= J_c(0) + 0.95 (J_c(K) - J_c(0)) of the centralized run on that network.", "",
         *table(rows), "", "## The paper's claims, as measured", "", *_claim_lines(cl, fwd), "", "## Figures", ""]
    L += [f"![{f}](figures/{f})" for f in figs]
    return "\n".join(L) + "\n"
