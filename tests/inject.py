"""Publish hostile messages on a live run's keys (used by test_distributed). Prints the counts sent.

usage: python tests/inject.py ROUTER_ENDPOINT RUN_DIR SECRET_FILE
(SECRET_FILE: the test channel's credentials, RUN_DIR/secrets/tester.secret of a run started with
DNPG_TEST_CHANNEL=1.) Started with the run: it builds its messages and opens its session meanwhile, and sends once
RUN_DIR/metrics.jsonl has a row (every process is running). The W messages have the run's own shape, so that each
is rejected for its one defect.
Every message goes to a key agent 1 listens on (agent/2/W/0, env/reward/1) and is malformed in
exactly one way; none may change the run.
"""
import json
import sys
from pathlib import Path

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dnpg.wire import protocol as pr  # noqa: E402
from dnpg.wire import routes  # noqa: E402
from dnpg.net.security import client_auth  # noqa: E402
from dnpg.net.transport import client_config, open_session, wait_until  # noqa: E402
from tests.e2e import metrics_rows  # noqa: E402
from tests.mutate import frame  # noqa: E402

from dnpg.model.config import load_scenario  # noqa: E402
from dnpg.model.problem import Problem  # noqa: E402

endpoint, run_dir, secret = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
run = json.loads((run_dir / "run.json").read_text())["run"]
keys = routes.Keys(run)
W = Problem(load_scenario(run_dir / "config.toml")).init.W0_np  # in the ball: only the planted defect counts
good = pr.WSchema(run=run, sender="agent/2", round=0, step=0, W=pr.Tensor.of(W)).model_dump()


def variant(**changes):
    d = json.loads(json.dumps({k: v for k, v in good.items() if k != "W"}))
    d["W"] = dict(good["W"])
    for k, v in changes.items():
        if k.startswith("W."):
            d["W"][k[2:]] = v
        elif v is None:
            d.pop(k)
        else:
            d[k] = v
    return frame(d) or msgpack.packb(d, use_bin_type=True)  # a W frame where the frame can hold the defect


cases = {
    "msgpack": [b"\xc1\xc1not msgpack", b""],
    "version": [variant(v=2), variant(v="1")],
    "schema": [variant(kind="nope"), variant(round=None), variant(extra_field=1), msgpack.packb([1, 2, 3])],
    "shape": [variant(**{"W.data": b"\x00" * 24}), variant(**{"W.shape": [*W.shape[:2], W.shape[2] + 1]})],
    "nonfinite": [variant(**{"W.data": np.full(W.size, np.nan).tobytes()}),
                  variant(**{"W.data": np.full(W.size, np.inf).tobytes()})],
    "sender": [variant(sender="agent/5"), variant(sender="env")],
    "run": [variant(run="some-other-run")],
}
sent = {k: 0 for k in cases}


s = open_session(client_config([endpoint], open_timeout_ms=60_000, **client_auth(secret)))
try:
    pub = s.declare_publisher(keys.W(2, 0), congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: metrics_rows(run_dir) >= 1, 120, interval=0.05, what="the run's first round")
    for reason, payloads in cases.items():
        for p in payloads:
            pub.put(p)
            sent[reason] += 1
    # a reward for agent 1 that claims to come from agent 2: wrong sender for env/reward/1
    rew = pr.Reward(run=run, sender="agent/2", round=0, agent=1, r=pr.Tensor.of(np.zeros(50)))
    s.put(keys.reward(1), pr.encode(rew), congestion_control=zenoh.CongestionControl.BLOCK)
    sent["sender"] += 1
    pub.undeclare()  # before close: a publisher left to the interpreter's teardown can hang the exit
finally:
    s.close()
print(json.dumps(sent))
