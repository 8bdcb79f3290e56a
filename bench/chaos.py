"""The nemesis (issue 26): seeded random fault schedules against real 3-2-1 runs, each run checked against the serial
model -- its digests must equal those of ``dnpg sim --replay`` of its own recorded decisions.

    python bench/chaos.py [--schedules 20] [--rounds 200] [--seed 0] [--out bench/results/nemesis.json]
                          [--no-netns] [--keep DIR]

Every process runs on its own (``dnpg prepare``, then ``dnpg router / recorder / envserver / coordinator / agent``,
each with only its own secret), as on several hosts: in the network namespaces of tests/netns.py (the router, the
recorder, the envserver and the coordinator in one, each agent in its own behind a veth link) when root may make
them, on loopback otherwise (``--no-netns``: no partitions then). A schedule is a seeded random list of faults, one
at a time, each kind at least once: SIGKILL of an agent and its restart 0.3-3 s later (it resumes from its
checkpoint); SIGSTOP of an agent for its lease + 1-3 s, then SIGCONT; SIGKILL of the router, the envserver or the
coordinator and its restart 0.5-2 s later; ``dnpg isolate`` of one or two agents and ``dnpg heal`` 3-8 rounds later;
a partition: the links of half the agents down for the lease + 1-3 s, then up. Each run is checked:

* it finished (the coordinator exited 0 with summary.json), every round 0..K-1 is in metrics.jsonl exactly once;
* no private reward reached another agent: an eavesdropper with agent 1's credentials, subscribed to every
  ``env/reward/<j>`` and to ``env/reward/**`` for the whole run, got agent 1's only (by the payload's agent; and those:
  the control; its own rewards on another agent's key are counted apart, a Zenoh labelling glitch); every
  reward in the message log went to the key of its own agent; no agent rejected a reward as another's;
* run digests == replay digests: ``dnpg sim --replay RUN_DIR`` gives the same theta_i, W_i (sha256), J of every
  round and every per-step W_i(t) of the message log (xxh3-128), or the first difference.

Prints one table per schedule (its faults, the checks) and a summary table (one row per schedule, the rows of
docs/robustness.md); writes the JSON report to --out.
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _cluster import LEASE_S, Cluster, done, wait  # noqa: E402
from _eavesdrop import privacy  # noqa: E402
from tests.netns import DNPG_BIN, Namespaces, netns_unavailable  # noqa: E402

KINDS = ["kill", "freeze", "router", "envserver", "coordinator", "isolate", "partition"]


def plan(seed: int, rounds: int, n: int, kinds: list[str]) -> list[dict]:
    """The schedule: every kind once plus 3-5 more, in random order, spread over rounds 5..K-20."""
    rng = random.Random(seed)
    todo = list(kinds)
    rng.shuffle(todo)
    todo += [rng.choice(kinds) for _ in range(rng.randint(3, 5))]
    span = max(1, (rounds - 25) // len(todo))
    out = []
    for j, kind in enumerate(todo):
        f = {"kind": kind, "round": 5 + j * span + rng.randrange(max(1, span // 2))}
        if kind in ("kill", "freeze"):
            f["agent"] = rng.randint(1, n)
        if kind == "kill":
            f["down_s"] = round(rng.uniform(0.3, 3.0), 2)
        elif kind in ("freeze", "partition"):
            f["down_s"] = round(LEASE_S + rng.uniform(1.0, 3.0), 2)
        elif kind in ("router", "envserver", "coordinator"):
            f["down_s"] = round(rng.uniform(0.5, 2.0), 2)
        if kind == "isolate":
            f["agents"] = sorted(rng.sample(range(1, n + 1), rng.randint(1, 2)))
            f["rounds"] = rng.randint(3, 8)
        if kind == "partition":
            f["agents"] = sorted(rng.sample(range(1, n + 1), n // 2))
        out.append(f)
    return out


def inject(c: Cluster, f: dict, log: list[dict]) -> None:
    """One fault, from its start to the run's recovery (two more rounds, or its end)."""
    kind, at = f["kind"], c.round()
    entry = {**f, "at_round": at, "t0": time.time()}
    if kind in ("kill", "freeze"):
        name = f"agent-{f['agent']}"
        if kind == "kill":
            c.kill(name)
            time.sleep(f["down_s"])
            c.spawn(name)
        else:
            c.signal(name, signal.SIGSTOP)
            time.sleep(f["down_s"])
            c.signal(name, signal.SIGCONT)
    elif kind in ("router", "envserver", "coordinator"):
        c.kill(kind)
        time.sleep(f["down_s"])
        if kind == "router":
            (c.logs / "router.ready").unlink(missing_ok=True)
        c.spawn(kind)
    elif kind == "isolate":
        agents = [str(i) for i in f["agents"]]
        p = c.cli("isolate", str(c.run_dir), *agents)
        entry["isolate"] = (p.stdout + p.stderr).strip()
        start = c.round()
        wait(lambda: c.round() >= start + f["rounds"] or done(c), 300, "the isolated rounds")
        p = c.cli("heal", str(c.run_dir), *agents)
        entry["heal"] = (p.stdout + p.stderr).strip()
    elif kind == "partition":
        c.link(f["agents"], False)
        time.sleep(f["down_s"])
        c.link(f["agents"], True)
    end = c.round()
    entry["end_round"] = end

    def recovered() -> bool:  # every agent live again, nobody isolated, two more rounds
        st = c.status()
        return st.get("live") == list(range(1, c.n + 1)) and not st.get("isolated") and st.get("round", -1) >= end + 2

    try:
        wait(lambda: recovered() or done(c), 300, f"the run to recover from the {kind}")
    except TimeoutError as e:
        entry["stalled"] = str(e)
    entry["recovered_s"] = round(time.time() - entry.pop("t0"), 2)
    log.append(entry)


def checks(run_dir: Path, rounds: int, spy: dict | None) -> dict:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    seen = Counter(r["round"] for r in rows)
    out = {"lost_rounds": sum(1 for k in range(rounds) if seen[k] == 0),
           "duplicated_rounds": sum(1 for c in seen.values() if c > 1)}
    out.update(privacy(run_dir, rows, spy))  # the eavesdropper, the message log, the agents' own rejections
    return out


def one(seed: int, rounds: int, tmp: Path, use_ns: bool) -> dict:
    run_dir = tmp / f"nemesis-{seed}"
    n = 6
    kinds = KINDS if use_ns else [k for k in KINDS if k != "partition"]
    faults = plan(seed, rounds, n, kinds)
    ns = Namespaces(n) if use_ns else None
    res: dict = {"seed": seed, "rounds": rounds, "netns": use_ns, "plan": faults}
    t0 = time.monotonic()
    c = None
    try:
        if ns:
            ns.create()
        c = Cluster(run_dir, rounds, n, ns)
        spy_file = run_dir / "eavesdrop.json"
        c.start(spy_file)
        wait(lambda: c.round() >= 0, 300, "round 0")
        log: list[dict] = []
        for f in faults:
            wait(lambda: c.round() >= f["round"] or done(c), 900, f"round {f['round']}")
            if done(c):
                break
            inject(c, f, log)
        res["faults_done"] = log
        try:
            wait(lambda: done(c), 900, "the coordinator to finish")
        except TimeoutError as e:
            res["timeout"] = str(e)
        res["coordinator_exit"] = c.procs["coordinator"].poll()
        wait(lambda: c.procs["recorder"].poll() is not None, 60, "the recorder to close the log")
    finally:
        if c is not None:
            if c.spy.poll() is None:
                c.spy.terminate()
                c.spy.wait(20)
            c.stop()
        if ns:
            ns.delete()
    res["wall_s"] = round(time.monotonic() - t0, 1)
    res["finished"] = res.get("coordinator_exit") == 0 and (run_dir / "summary.json").exists()
    spy = json.loads(spy_file.read_text()) if spy_file.exists() else None
    res.update(checks(run_dir, rounds, spy))
    res["faults"] = dict(Counter(f["kind"] for f in res.get("faults_done", [])))
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    res["events"] = dict(Counter(e["event"] for e in summary.get("faults", [])))
    t1 = time.monotonic()
    p = subprocess.run([*DNPG_BIN, "sim", "--replay", str(run_dir), "--json", "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=3600)
    try:
        rep = json.loads(p.stdout)
    except ValueError:
        rep = {"equal": False, "error": (p.stderr or p.stdout).strip()[-400:]}
    res["replay"] = {k: rep.get(k) for k in ("equal", "first_difference", "W_compared", "logged_missing_in_replay",
                                             "decisions", "digests_equal", "J_differ", "stalled_in_round", "notes",
                                             "error")}
    res["replay"]["wall_s"] = round(time.monotonic() - t1, 1)
    res["replay_equal"] = bool(rep.get("equal"))
    return res


def table(r: dict) -> str:
    lines = [f"schedule {r['seed']}: {r['rounds']} rounds, {'netns' if r['netns'] else 'loopback'}, "
             f"{r['wall_s']} s; finished {r['finished']}, lost {r['lost_rounds']}, duplicated {r['duplicated_rounds']}, "
             f"rewards private {r['rewards_private']} (own on other keys {r.get('eavesdropper_own_on_other_keys', 0)}), "
             f"replay == run {r['replay_equal']} "
             f"({r['replay'].get('W_compared')} per-step W compared)",
             "  | fault | at round | detail | recovered in |", "  |---|---|---|---|"]
    for f in r.get("faults_done", []):
        what = {k: f[k] for k in ("agent", "agents", "down_s", "rounds") if k in f}
        lines.append(f"  | {f['kind']} | {f['at_round']} | {json.dumps(what)} | {f['recovered_s']} s"
                     f"{' STALLED' if 'stalled' in f else ''} |")
    if not r["replay_equal"]:
        lines.append(f"  replay: {json.dumps(r['replay'].get('first_difference') or r['replay'].get('error'))}")
    return "\n".join(lines)


def summary_table(runs: list[dict], kinds: list[str]) -> str:
    head = "| schedule | rounds | finished | lost / dup. | " + " | ".join(kinds) + " | decisions | W compared | replay == run |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in runs:
        dec = sum((r["replay"].get("decisions") or {}).values())
        lines.append(f"| {r['seed']} | {r['rounds']} | {'yes' if r['finished'] else 'NO'} | "
                     f"{r['lost_rounds']} / {r['duplicated_rounds']} | "
                     + " | ".join(str(r["faults"].get(k, 0)) for k in kinds)
                     + f" | {dec} | {r['replay'].get('W_compared')} | {'yes' if r['replay_equal'] else 'NO'} |")
    tot = Counter()
    for r in runs:
        tot.update(r["faults"])
    lines.append(f"| all {len(runs)} | | {sum(r['finished'] for r in runs)}/{len(runs)} | "
                 f"{sum(r['lost_rounds'] for r in runs)} / {sum(r['duplicated_rounds'] for r in runs)} | "
                 + " | ".join(str(tot.get(k, 0)) for k in kinds)
                 + f" | | | {sum(r['replay_equal'] for r in runs)}/{len(runs)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--schedules", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="the first schedule's seed (then seed+1, ...)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "nemesis.json")
    ap.add_argument("--no-netns", action="store_true", help="loopback only (no partitions)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run directories here")
    a = ap.parse_args()
    why = None if a.no_netns else netns_unavailable()
    use_ns = not a.no_netns and why is None
    if why and not a.no_netns:
        print(f"no network namespaces ({why}): loopback, no partitions", file=sys.stderr)
    kinds = KINDS if use_ns else [k for k in KINDS if k != "partition"]
    runs = []
    with tempfile.TemporaryDirectory(prefix="dnpg-nemesis-") as tmp:
        base = a.keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for s in range(a.seed, a.seed + a.schedules):
            r = one(s, a.rounds, base, use_ns)
            runs.append(r)
            print(table(r), flush=True)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps({"bench": "nemesis", "kinds": kinds, "runs": runs}, indent=1) + "\n")
    tot = Counter()
    for r in runs:
        tot.update(r["faults"])
    report = {"bench": "nemesis", "date": time.strftime("%Y-%m-%d"), "kinds": kinds, "schedules": len(runs),
              "rounds_each": a.rounds, "finished": sum(r["finished"] for r in runs),
              "lost_rounds": sum(r["lost_rounds"] for r in runs),
              "duplicated_rounds": sum(r["duplicated_rounds"] for r in runs),
              "rewards_private": sum(r["rewards_private"] for r in runs),
              "own_rewards_on_other_keys": sum(r.get("eavesdropper_own_on_other_keys", 0) for r in runs),
              "replay_equal": sum(r["replay_equal"] for r in runs), "faults": dict(tot), "runs": runs}
    a.out.write_text(json.dumps(report, indent=1) + "\n")
    print(summary_table(runs, kinds))
    print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
