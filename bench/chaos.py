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
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.netns import DNPG_BIN, Namespaces, netns_unavailable  # noqa: E402

KINDS = ["kill", "freeze", "router", "envserver", "coordinator", "isolate", "partition"]
LEASE_S = 2.0  # runtime.lease_s (the default)
PORT = 7447


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


class Cluster:
    """One run's processes, each started like on its own host, and the nemesis's hands on them."""

    def __init__(self, run_dir: Path, rounds: int, n: int, ns: Namespaces | None):
        self.run_dir, self.n, self.ns = run_dir, n, ns
        self.logs, self.secrets = run_dir / "logs", run_dir / "secrets"
        self.procs: dict[str, subprocess.Popen] = {}
        self.history: list[dict] = []
        self.started: list[subprocess.Popen] = []
        self.port = PORT if ns else free_port()
        self.router_ep = f"tcp/{ns.router_addr(1)}:{PORT}" if ns else f"tcp/127.0.0.1:{self.port}"
        sets = ["train.rounds=%d" % rounds, "critic.T_c=20", "runtime.resend_s=1.0"]
        subprocess.run([*DNPG_BIN, "prepare", "scenarios/path-3-2-1.toml", "--out", str(run_dir), "--router",
                        self.router_ep, *[a for s in sets for a in ("--set", s)]], cwd=ROOT, check=True,
                       capture_output=True, text=True, timeout=300)
        self.run = json.loads((run_dir / "run.json").read_text())["run"]

    def _popen(self, name: str, where: str | None, args: list[str]) -> subprocess.Popen:
        cmd = ([*(["ip", "netns", "exec", where] if where else []), *DNPG_BIN, *args])
        with open(self.logs / f"{name}.log", "ab") as f:
            p = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True)
        self.started.append(p)
        return p

    def _args(self, name: str) -> tuple[str | None, list[str]]:
        ns, rd, sec = self.ns, str(self.run_dir), lambda u: ["--secret", str(self.secrets / f"{u}.secret")]  # noqa: E731
        local = ["--connect", f"tcp/127.0.0.1:{self.port}", "--run-dir", rd]
        home = ns.router if ns else None
        if name == "router":
            listen = [a for i in (ns.agents if ns else ()) for a in ("--listen", f"tcp/{ns.router_addr(i)}:{PORT}")]
            return home, ["router", "--listen", f"tcp/127.0.0.1:{self.port}", *listen, "--dictionary",
                          str(self.secrets / "router.dictionary"), "--acl", str(self.secrets / "router.acl.json"),
                          "--ready-file", str(self.logs / "router.ready"), "--lease-ms", str(int(LEASE_S * 1000))]
        if name == "recorder":
            return home, ["recorder", *local, *sec("recorder"), "--record", "sample", "--ready-file",
                          str(self.logs / "recorder.ready")]
        if name in ("envserver", "coordinator"):
            return home, [name, *local, *sec(name)]
        i = int(name.split("-")[1])
        ep = f"tcp/{ns.router_addr(i)}:{PORT}" if ns else f"tcp/127.0.0.1:{self.port}"
        return (ns.agents[i] if ns else None), ["agent", "--id", str(i), "--connect", ep, "--run-dir", rd,
                                                *sec(f"agent-{i}")]

    def spawn(self, name: str) -> None:
        where, args = self._args(name)
        self.procs[name] = p = self._popen(name, where, args)
        role, ident = (name.split("-")[0], int(name.split("-")[1])) if name.startswith("agent-") else (name, 0)
        self.history.append({"role": role, "id": ident, "pid": p.pid, "host": socket.gethostname(), "port": None,
                             "log": f"logs/{name}.log", "name": name})
        # processes.json as dnpg run writes it (dnpg status, dnpg isolate read it)
        (self.run_dir / "processes.json").write_text(json.dumps(
            [{**{k: v for k, v in h.items() if k != "name"}, "current": h["pid"] == self.procs[h["name"]].pid}
             for h in self.history], indent=1))

    def start(self, eavesdrop: Path) -> None:
        self.logs.mkdir(exist_ok=True)
        self.spawn("router")
        wait(lambda: (self.logs / "router.ready").exists(), 60, "the router")
        self.spawn("recorder")
        wait(lambda: (self.logs / "recorder.ready").exists(), 120, "the recorder")
        where = self.ns.agents[1] if self.ns else None
        ep = f"tcp/{self.ns.router_addr(1)}:{PORT}" if self.ns else f"tcp/127.0.0.1:{self.port}"
        self.spy = subprocess.Popen([*(["ip", "netns", "exec", where] if where else []), sys.executable,
                                     str(ROOT / "bench" / "_eavesdrop.py"), ep, str(self.secrets / "agent-1.secret"),
                                     self.run, str(self.n), "1", str(eavesdrop)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                    stderr=open(self.logs / "eavesdrop.log", "ab"), start_new_session=True)
        self.started.append(self.spy)
        wait(lambda: Path(str(eavesdrop) + ".ready").exists(), 60, "the eavesdropper")
        for name in ["envserver", *(f"agent-{i}" for i in range(1, self.n + 1))]:
            self.spawn(name)
        self.spawn("coordinator")

    def status(self) -> dict:
        try:
            return json.loads((self.run_dir / "status.json").read_text())
        except (OSError, ValueError):
            return {}

    def round(self) -> int:
        return int(self.status().get("round", -1) or -1)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
            p.wait(10)

    def signal(self, name: str, sig: int) -> None:
        os.kill(self.procs[name].pid, sig)

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        where = self.ns.router if self.ns else None
        return subprocess.run([*(["ip", "netns", "exec", where] if where else []), *DNPG_BIN, *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)

    def link(self, agents: list[int], up: bool) -> None:
        for i in agents:
            self.ns.link(i, up)

    def stop(self) -> None:
        """Every process this run started, the router last; SIGKILL for what stays (and SIGCONT first)."""
        order = sorted(self.started, key=lambda p: p is self.procs.get("router"))
        for p in order:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                    p.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 15
        for p in order:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def wait(pred, timeout: float, what: str, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)
    return True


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


def done(c: Cluster) -> bool:
    return c.procs["coordinator"].poll() is not None and (c.run_dir / "summary.json").exists()


def checks(run_dir: Path, rounds: int, spy: dict | None) -> dict:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    seen = Counter(r["round"] for r in rows)
    out = {"lost_rounds": sum(1 for k in range(rounds) if seen[k] == 0),
           "duplicated_rounds": sum(1 for c in seen.values() if c > 1)}
    # private rewards: the eavesdropper, the message log, the agents' own rejections
    # a leak is another agent's reward in the payload, whatever key it came on; the key alone can mislead: Zenoh
    # (1.x) has delivered, after a partition healed, a few of agent 1's own rewards to this session labelled with the
    # key of another agent's reward that the router had refused it (docs/robustness.md): counted apart, not a leak
    owners = (spy or {}).get("owners", {})
    leaks = {k: v for k, v in owners.items() if k != "1"}
    control = owners.get("1", 0)
    mislabelled = sum(v for k, v in (spy or {}).get("samples", {}).items() if k != "1") - sum(leaks.values())
    bad_log = 0
    if (run_dir / "messages.mcap").exists():
        from dnpg.msglog.reader import Log
        with Log(run_dir) as lg:
            for r in lg.records("env/reward/*", vectors=False):
                bad_log += r.kind != "reward" or lg.rel(r.key) != f"env/reward/{r.doc.get('agent')}"
    rejected = sum(v.get("sender", 0) for r in rows for v in r.get("rejected_by_agent", {}).values())
    out.update({"eavesdropper_own_rewards": control, "eavesdropper_others": leaks,
                "eavesdropper_own_on_other_keys": mislabelled,
                "eavesdropper_odd": (spy or {}).get("odd", []), "log_misrouted_rewards": bad_log,
                "agents_rejected_foreign": rejected,
                "rewards_private": spy is not None and control > 0 and not leaks and bad_log == 0 and rejected == 0})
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
