"""Publish definite-defect mutants (tests/mutate.py DEFINITE) of every message type into a live run.

usage: python tests/fuzz_inject.py ROUTER_ENDPOINT SECRET_FILE TEMPLATES PER_TYPE RUN_DIR
SECRET_FILE: RUN_DIR/secrets/tester.secret of a run started with DNPG_TEST_CHANNEL=1 (the test channel
may publish on every key of the run). TEMPLATES: a msgpack file {"cap": int, "templates": {key: payload}}
of well-formed messages of each type (tests/test_fuzz.py builds it, so this process needs no torch and
starts fast). Sending starts once RUN_DIR/metrics.jsonl has a row (every process is running); every
payload sent carries a defect each receiver detects whatever its state, so none may change the run.
Prints {"by_kind": {kind: sent}, "seconds": s, "rows_before": r0, "rows_after": r1} as the last line.
"""
import json
import os
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from dnpg.net.security import client_auth  # noqa: E402
from dnpg.net.transport import client_config, open_session, wait_until  # noqa: E402
from tests import mutate  # noqa: E402
from tests.e2e import metrics_rows  # noqa: E402

endpoint, secret, templates_file, per_type, run_dir = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), Path(sys.argv[5])
spec = msgpack.unpackb(Path(templates_file).read_bytes(), raw=False)
cap, templates = spec["cap"], spec["templates"]


# Making the mutants is this process's work (about 60 us each); the run it floods is nine processes. On a loaded
# machine (a test suite beside it) an even share of the CPU let the flood take 39 s against 17-20 alone, while the run
# went on making rounds (263 of its 300): a higher priority keeps the flood as fast as the receivers let it be
# (where raising it is not allowed, the share stays even).
try:
    os.nice(-10)
except OSError:
    pass
rng = np.random.default_rng(7)
sent = {}
s = open_session(client_config([endpoint], open_timeout_ms=60_000, **client_auth(secret)))
try:
    pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in templates}
    wait_until(lambda: metrics_rows(run_dir) >= 1, 600, interval=0.05, what="the run's first round")
    r0, t0 = metrics_rows(run_dir), time.monotonic()
    left = {k: per_type for k in templates}
    while any(left.values()):  # interleave the types, a batch of each at a time
        for key, payload in templates.items():
            k = min(left[key], 100)
            kind = mutate.decoded(payload)["kind"]
            for m in mutate.mutants(payload, rng, k, cap, definite=True):
                pubs[key].put(m)
            left[key] -= k
            sent[kind] = sent.get(kind, 0) + k
    took, r1 = time.monotonic() - t0, metrics_rows(run_dir)
    for pub in pubs.values():
        pub.undeclare()  # before close: a publisher left to the interpreter's teardown can hang the exit
finally:
    s.close()
print(json.dumps({"by_kind": sent, "seconds": round(took, 2), "rows_before": r0, "rows_after": r1}))
