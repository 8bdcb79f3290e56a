"""Publish definite-defect mutants (tests/mutate.py DEFINITE) of every message type into a live run.

usage: python tests/fuzz_inject.py ROUTER_ENDPOINT RUN_ID SECRET_FILE PER_TYPE
SECRET_FILE: RUN_DIR/secrets/tester.secret of a run started with DNPG_TEST_CHANNEL=1 (the test channel
may publish on every key of the run). Templates are well-formed messages of each type built from the
run's config; every payload sent carries a defect each receiver detects whatever its state, so none
may change the run. Prints {"by_kind": {kind: sent}, "seconds": s} as the last line.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dnpg import protocol as pr  # noqa: E402
from dnpg.config import load_scenario  # noqa: E402
from dnpg.problem import Problem  # noqa: E402
from dnpg.security import client_auth  # noqa: E402
from dnpg.transport import client_config, open_session  # noqa: E402
from tests import mutate  # noqa: E402

endpoint, run, secret, per_type = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
run_dir = Path(secret).parent.parent
problem = Problem(load_scenario(run_dir / "config.toml"))
sc, n, init = problem.scenario, problem.n, problem.init
keys = pr.Keys(run)
cap = pr.message_cap(problem)
T = pr.Tensor.of
zi = lambda *shape: np.zeros(shape, dtype=np.int64)  # noqa: E731
templates = {
    keys.round: pr.RoundStart(run=run, sender="coord", round=1, live=list(range(1, n + 1))),
    keys.stop: pr.Stop(run=run, sender="coord", round=0, reason="done"),
    keys.theta(1): pr.Theta(run=run, sender="agent/1", round=1, theta=T(init.theta0(1)), W=T(init.W0)),
    keys.batch: pr.Batch(run=run, sender="env", round=1, s=T(zi(sc.critic.T_c, n)), a=T(zi(sc.critic.T_c, n)),
                         s2=T(zi(sc.critic.T_c, n)), a2=T(zi(sc.critic.T_c, n)), bs=T(zi(sc.actor.batch, n)),
                         ba=T(zi(sc.actor.batch, n))),
    keys.reward(1): pr.Reward(run=run, sender="env", round=1, agent=1, r=T(np.full(sc.critic.T_c, -0.5))),
    keys.W(2): pr.WMsg(run=run, sender="agent/2", round=1, step=0, W=T(init.W0)),
    keys.report(1): pr.Report(run=run, sender="agent/1", round=1, td_error=0.1, critic_s=0.1, actor_s=0.1,
                              theta_digest="0" * 64, W_digest="0" * 64),
    keys.eval: pr.Eval(run=run, sender="env", round=1, J=-0.1, consensus_error=0.0, forward_prob=[0.5] * n),
}
rng = np.random.default_rng(7)
sent = {}
s = open_session(client_config([endpoint], **client_auth(secret)))
t0 = time.monotonic()
try:
    pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in templates}
    left = {k: per_type for k in templates}
    while any(left.values()):  # interleave the types, a batch of each at a time, for the run's whole duration
        for key, msg in templates.items():
            k = min(left[key], 200)
            for m in mutate.mutants(pr.encode(msg), rng, k, cap, definite=True):
                pubs[key].put(m)
            left[key] -= k
            sent[msg.kind] = sent.get(msg.kind, 0) + k
        time.sleep(0.01)
finally:
    s.close()
print(json.dumps({"by_kind": sent, "seconds": round(time.monotonic() - t0, 2)}))
