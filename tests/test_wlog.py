"""The sender's log of its W stream (dnpg.net.wlog.WLogTap): noted only while a subscriber matches, sent at the round's
end (or when KEEP entries wait), and every entry what the recorder would have written itself."""
from __future__ import annotations

import math

import msgpack
import numpy as np
from xxhash import xxh3_128_hexdigest

from dnpg.net.wlog import WLogTap
from dnpg.wire import protocol as pr
from dnpg.wire import routes

RUN = "run-wlog"


class _Status:
    def __init__(self, pub):
        self.pub = pub

    @property
    def matching(self):
        return self.pub.match


class _Pub:
    """A publisher whose matching status the test sets (``match``); like Zenoh's, it tells its matching listeners."""

    def __init__(self):
        self._match, self.listeners = False, []
        self.matching_status = _Status(self)

    @property
    def match(self):
        return self._match

    @match.setter
    def match(self, value):
        changed, self._match = value != self._match, value
        for handler in self.listeners if changed else []:
            handler(self.matching_status)

    def declare_matching_listener(self, handler):
        self.listeners.append(handler)
        return handler


class _Shell:
    def __init__(self):
        self.pub, self.puts = _Pub(), []

    def publisher(self, key):
        return self.pub

    def put(self, key, payload):
        self.puts.append((key, payload))


def _W(rnd: int, step: int, seq: int, shape=(2, 3, 4)) -> tuple[str, pr.WMsg]:
    keys = routes.Keys(RUN)
    data = np.random.default_rng(seq).normal(size=shape).tobytes()
    return keys.W(1, step % 2), pr.w_message(RUN, "agent/1", rnd, step, seq, data, list(shape))


def test_nothing_kept_without_a_subscriber_then_every_put_logged():
    sh = _Shell()
    tap = WLogTap(sh, routes.Keys(RUN), 1, [2, 3, 4])
    for t in range(3):
        key, m = _W(0, t, t + 1)
        tap.add(key, m, len(m.frame))
    tap.flush()
    assert tap.kept == [] and sh.puts == []  # nobody records: no work, nothing sent
    sh.pub.match = True  # a recorder attached
    sent = [_W(1, t, 10 + t) for t in range(5)]
    for key, m in sent:
        tap.add(key, m, len(m.frame))
    assert len(tap.kept) == 5 and sh.puts == []  # sent at the flush (the round's end)
    tap.flush()
    (key, payload), = sh.puts
    assert key == routes.Keys(RUN).wlog(1)
    msg = pr.decode(payload)
    routes.check(routes.Keys(RUN), key, msg)
    assert type(msg) is pr.WLog and msg.shape == [2, 3, 4] and msg.round == 1
    assert msg.steps == list(range(5)) and msg.phases == [t % 2 for t in range(5)] and msg.seqs == list(range(10, 15))
    assert msg.wire_bytes == [len(m.frame) for _, m in sent]
    for k, (_, m) in enumerate(sent):
        v = np.frombuffer(m.W.data, "<f8")
        assert msg.digests[k] == xxh3_128_hexdigest(v.tobytes()) and msg.norms[k] == math.sqrt(float(v @ v))
    assert msg.pub_ns == sorted(msg.pub_ns) and msg.pub_ns[0] > 0


def test_entries_bounded_and_a_departed_subscriber_drops_the_rest(monkeypatch):
    sh = _Shell()
    sh.pub.match = True
    tap = WLogTap(sh, routes.Keys(RUN), 1, [2, 3, 4])
    monkeypatch.setattr(WLogTap, "KEEP", 3)
    for t in range(7):
        key, m = _W(0, t, t + 1)
        tap.add(key, m, len(m.frame))
    assert len(sh.puts) == 2 and len(tap.kept) == 1  # 3 + 3 went out as the budget filled; no frame is kept
    assert all(type(x) is not pr.WMsg for e in tap.kept for x in e)
    assert [len(msgpack.unpackb(p)["seqs"]) for _, p in sh.puts] == [3, 3]
    sh.pub.match = False  # the recorder left
    tap.flush()
    assert len(sh.puts) == 2 and tap.kept == [] and not tap.active


def test_hostile_wlog_payloads_never_break_the_recorder(tmp_path):
    """Mutants of a real WLog (tests/mutate.py: bit flips, truncation, garbage, wrong kinds, fields deleted, swapped,
    out of range, ...): the message log rejects each with a reason or logs a valid one, never raises, and the file
    stays readable."""
    import shutil
    from pathlib import Path

    from dnpg.msglog.logs import Log
    from dnpg.msglog.recorder import McapLog
    from tests import mutate
    keys = routes.Keys(RUN)
    shutil.copy(Path(__file__).parent.parent / "scenarios/path-3-2-1.toml", tmp_path / "config.toml")
    sh = _Shell()
    sh.pub.match = True
    tap = WLogTap(sh, keys, 1, [2, 3, 4])
    for t in range(4):
        key, m = _W(0, t, t + 1)
        tap.add(key, m, len(m.frame))
    tap.flush()
    (key, payload), = sh.puts
    mlog = McapLog(tmp_path / "messages.mcap", run=RUN, mode="distributed", record="sample", every=1, rounds=1)
    rng = np.random.default_rng(7)
    bad = mutate.mutants(payload, rng, 1000, 1 << 20)
    logged = sum(mlog.add_payload(key, p, 1 + k) is not None for k, p in enumerate(bad))
    assert mlog.add_payload(key, payload, 10**6) is not None
    mlog.close()
    rejected = sum(t["rejected"] for t in mlog.totals.values())
    assert rejected + logged == len(bad) and rejected > 0.9 * len(bad)
    with Log(tmp_path) as lg:
        assert sum(1 for _ in lg.records()) == mlog.count
