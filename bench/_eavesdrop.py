"""The nemesis's eavesdropper (bench/chaos.py): a Zenoh client with agent I's own credentials that subscribes to every
agent's private reward key, and to all of them at once, for the whole run; on SIGTERM it writes how many samples
arrived on which key and whose reward each payload is. Agent I's own rewards are the control (they must arrive);
another agent's is a leak. ``privacy`` is the nemesis's verdict from that file, the run's message log and metrics.

    python bench/_eavesdrop.py ENDPOINT SECRET RUN N I OUT.json
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))



def privacy(run_dir: Path, rows: list[dict], spy: dict | None, me: int = 1) -> dict:
    """Did a private reward reach another agent? The eavesdropper's file (``spy``), the message log's reward keys and
    the agents' own rejections (``rows``: metrics.jsonl). A leak is another agent's reward in the payload, whatever
    key it came on; the key alone can mislead: Zenoh (1.x) has delivered, after a partition healed, a few of agent
    1's own rewards to this session labelled with the key of another agent's reward that the router had refused it
    (docs/robustness.md): counted apart, not a leak."""
    owners = (spy or {}).get("owners", {})
    leaks = {k: v for k, v in owners.items() if k != str(me)}
    control = owners.get(str(me), 0)
    mislabelled = sum(v for k, v in (spy or {}).get("samples", {}).items() if k != str(me)) - sum(leaks.values())
    bad_log = 0
    if (run_dir / "messages.mcap").exists():
        from dnpg.msglog.reader import Log
        with Log(run_dir) as lg:
            for r in lg.records("env/reward/*", vectors=False):
                bad_log += r.kind != "reward" or lg.rel(r.key) != f"env/reward/{r.doc.get('agent')}"
    rejected = sum(v.get("sender", 0) for r in rows for v in r.get("rejected_by_agent", {}).values())
    return {"eavesdropper_own_rewards": control, "eavesdropper_others": leaks,
            "eavesdropper_own_on_other_keys": mislabelled, "eavesdropper_odd": (spy or {}).get("odd", []),
            "log_misrouted_rewards": bad_log, "agents_rejected_foreign": rejected,
            "rewards_private": spy is not None and control > 0 and not leaks and bad_log == 0 and rejected == 0}


def main() -> None:
    from dnpg.net.security import client_auth
    from dnpg.net.transport import client_config, open_session
    from dnpg.wire import protocol as pr
    endpoint, secret, run, n, me, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
    seen: Counter = Counter()  # samples by the key they came on
    owner: Counter = Counter()  # samples by whose reward the payload is
    odd: list[dict] = []  # samples on any key but its own reward key: what they are (key, whose reward, when)
    lock, done = threading.Lock(), threading.Event()
    session = open_session(client_config([endpoint], open_timeout_ms=30_000, **client_auth(secret)))
    root = f"dnpg/v1/{run}/env/reward"

    def count(sample) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        try:  # whose reward it is: the payload says, whatever key it came on
            msg = pr.decode(data)
            whose = str(getattr(msg, "agent", None)) if msg.kind == "reward" else f"not a reward: {msg.kind}"
        except Exception as e:  # noqa: BLE001 -- a report, whatever it is
            msg, whose = None, f"undecodable: {type(e).__name__}"
        with lock:
            seen[key] += 1
            owner[whose] += 1
            if key != f"{root}/{me}" and len(odd) < 20:  # anything but its own reward key: what it is
                what = {"key": key, "kind": str(sample.kind), "bytes": len(data), "at": time.time(), "agent": whose}
                if msg is not None:
                    what.update(msg=msg.kind, sender=msg.sender, round=msg.round)
                odd.append(what)

    subs = [session.declare_subscriber(f"{root}/{j}", count) for j in range(1, n + 1)]
    subs.append(session.declare_subscriber(f"{root}/**", count))
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    Path(out + ".ready").write_text("ready\n")
    done.wait()
    with lock:
        got = {k.removeprefix(root + "/"): v for k, v in seen.items()}
    Path(out).write_text(json.dumps({"agent": me, "samples": got, "owners": dict(owner), "odd": odd}) + "\n")
    for s in subs:
        s.undeclare()
    session.close()


if __name__ == "__main__":
    main()
