"""The message log: every message of a run on ``dnpg/v1/<run>/**``, written to RUN_DIR/messages.mcap.

Two writers share :class:`McapLog`: the recorder process of ``dnpg run`` (a trusted Zenoh client
of the router, ``dnpg recorder --connect EP --run-dir DIR``) and the in-memory bus tap of
``dnpg sim`` (:class:`BusTap`), so that logs of the two modes can be compared message by message.

File layout (MCAP, chunked, LZ4; ``--record all`` from the recorder process uncompressed; with a summary
section; opens in Foxglove):

* **One JSON channel per key**: topic = the full key (``dnpg/v1/<run>/agent/3/W``), message
  encoding ``json``, schema ``dnpg.<kind>`` (encoding ``jsonschema``: the pydantic model's
  ``model_json_schema()`` with every tensor replaced by ``{dtype, shape, norm, sha256, ...}``).
  Every message of the bus is one JSON message holding the header (v, kind, run, sender, round,
  step, seq), every scalar field, and ``wire_bytes`` (its size on the wire). MCAP's ``log_time``
  is when the recorder received it, ``publish_time`` when it was published (below), ``sequence``
  the header's ``seq``.
* Small tensors (the envserver's batch, the private rewards) are kept in the JSON as ``values``
  (nested lists in the tensor's shape) next to their digest and norm.
* **Parameter vectors** (``W`` of W messages, ``theta`` and ``W`` of theta messages) appear in the
  JSON as digest + L2 norm + ``stored``. The digest of a theta message's vectors is ``sha256`` of the
  raw little-endian float64 bytes (as in summary.json: ``dnpg.model.networks.digest``); that of the
  per-step W_i(t) of a W message, the bulk of the traffic, is ``xxh3_128`` of the same bytes (128-bit,
  non-cryptographic, ~20x cheaper: it identifies the vector, e.g. to compare a distributed log with a
  serial one message by message). When stored, the raw bytes go, right after the JSON message, to a second channel
  per key and field: topic ``<key>#<field>`` (``#`` never occurs in a Zenoh key), message
  encoding ``raw-f64le``, no schema, channel metadata ``{key, field, dtype, shape}``; same
  log time and sequence as its JSON message. Foxglove lists but does not decode these channels.
* Who logs the W stream: with ``--record all`` the recorder subscribes to every key of the run and logs the W
  messages as they come off the wire (vectors included). With ``--record sample`` (the default of ``dnpg run``) it
  subscribes to every route but the W stream (``routes.recorder_subscriptions``): each agent logs the W messages it
  puts and sends the log once a round (``WLog`` on ``agent/<i>/wlog``, ``dnpg.net.wlog``); every entry becomes the
  W message's record, the same document the recorder would write for it (``log_time`` = ``publish_time`` = the
  sender's clock at its put), and the WLog itself a one-line summary record. The router never copies the W stream
  to the recorder (bench/recording.py: a subscriber that only drops every sample of the run costs 11-17% of its CPU).
  What the sample log cannot hold: a foreign payload on a W key (the router's ACL lets only agent i publish on
  ``agent/<i>/W/*``; its receivers count and log what they reject) and the W messages of a round an agent was
  killed in before its WLog went out (it publishes them again when it redoes the round).
* What is stored: ``--record all``: every vector. ``--record sample``: the vectors of the theta messages
  (theta_i(k), W_i(k) at the end of round k) of rounds with ``k % every == 0``, plus the last training round and the final evaluation round (k >= K-1);
  the per-step W_i(t) of the consensus loop (T_c per agent per round: almost all the traffic) and the
  other rounds keep the digest and norm only. About 88 MB per 1000 rounds of the shipped 3-2-1
  (bench/recording.py reports MB per 1000 rounds).
* **Rejected messages** (fail :func:`dnpg.wire.protocol.decode` or :func:`dnpg.wire.routes.check`) go to
  topic ``<key>#rejected``, schema ``dnpg.rejected``: reason, detail, wire_bytes, the payload
  (base64, at most 64 KiB) and the header fields it claimed, if any. This is the protocol's
  check only: a well-formed message that a core later rejects (wrong shape for the run, stale
  round) is logged as a normal message.
* Metadata records: ``dnpg.run`` at the start (run, mode, record, every, rounds, what publish_time
  means), ``dnpg.totals`` at the end (per key: count, wire bytes, rejected, vectors stored).

Publish time: messages carry no timestamp. Distributed mode uses the Zenoh sample's timestamp:
the router stamps every sample that arrives without one (``timestamping`` is on for routers by
default), so publish_time is the router's HLC time at ingress, one hop after the publisher's
put; if publishers enable ``timestamping/enabled`` in their own session config, it becomes the
publisher's own time with no change here. Without a timestamp, publish_time = log_time. Serial
mode has one clock: publish_time = log_time = delivery time on the in-memory bus.

The recorder process declares its subscribers, then the liveliness token
``dnpg/v1/<run>/alive/recorder/0`` and the ready file (``--ready-file``; ``dnpg run`` starts the
coordinator only once it exists, so the log starts with round 0). Zenoh's callback only enqueues
(key, payload, arrival time, timestamp); the main thread decodes and writes.

The file is written to ``messages.mcap.partial`` (mode 0600: it holds private rewards), then
flushed, fsynced and renamed to ``messages.mcap`` when the recorder closes: on a valid Stop
(after a short quiet period, to catch stragglers), on SIGINT/SIGTERM, or at the end of ``dnpg sim``.
"""
from __future__ import annotations

import base64
import json
import math
import os
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack

from dnpg.msglog.schema import REJECTED_SCHEMA, finite, message_schema, tensor_json  # noqa: F401 (message_schema: re-exported)
from dnpg.wire import protocol as pr

from dnpg.wire import routes


LOG_NAME = "messages.mcap"
RECORD_MODES = ("sample", "all", "off")
RAW_ENCODING = "raw-f64le"
VECTOR_FIELDS = {"theta": ("theta", "W"), "W": ("W",)}  # kind -> tensor fields kept as raw channels
REJECTED_PAYLOAD_MAX = 64 * 1024
STOP_QUIET_S = 0.3   # after a valid Stop: keep writing until the bus was quiet this long ...
STOP_MAX_S = 3.0     # ... but no longer than this
SWITCH_INTERVAL_S = 0.0005  # GIL slice of the recorder process (Python's default is 5 ms)
# the recorder's main thread takes queued samples every 2 ms when idle (--record all: the W stream comes through it),
# every 20 ms with --record sample (a few dozen messages a round: waking 500 times a second cost more than them)
DRAIN_S = {"all": 0.002, "sample": 0.02}

def _ntp_ns(ts) -> int | None:
    """ns since the UNIX epoch of a zenoh.Timestamp (None if absent)."""
    if ts is None:
        return None
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except Exception:  # an API difference must not lose the message
        return None


class McapLog:
    """Writes one run's messages.mcap (see the module docstring for the layout)."""

    def __init__(self, path: str | Path, *, run: str, mode: str, record: str = "sample", every: int = 10,
                 rounds: int | None = None, publish_time: str = "log_time", compression: str = "lz4"):
        if record not in ("sample", "all"):
            raise ValueError(f"record mode {record!r}")
        if every < 1:
            raise ValueError("every must be >= 1")
        try:
            from mcap.writer import CompressionType, Writer
        except ImportError:  # optional dependency (pip install 'dnpg[log]')
            from dnpg.errors import UserError
            raise UserError("the message log needs the mcap package (pip install mcap); or pass --record off") from None
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.keys = routes.Keys(run)
        self.record, self.every, self.rounds = record, every, rounds
        fd = os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(fd, 0o600)  # also when the file existed with another mode
        self._f = os.fdopen(fd, "wb", buffering=1 << 20)
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, compression=comp, chunk_size=4 << 20)
        self._w.start(profile="", library="dnpg recorder (mcap-python)")
        self._w.add_metadata("dnpg.run", {
            "run": run, "mode": mode, "record": record, "every": str(every),
            "rounds": "" if rounds is None else str(rounds), "protocol": str(pr.VERSION),
            "publish_time": publish_time})
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple, int] = {}
        self._W_head: dict[tuple, str] = {}  # (sender, shape) -> the constant start of its W documents
        self.totals: dict[str, dict[str, int]] = defaultdict(lambda: {"count": 0, "bytes": 0, "rejected": 0,
                                                                     "rejected_bytes": 0, "stored": 0, "kind": ""})
        self.count = 0
        self.closed = False

    # -- channels ------------------------------------------------------------------------
    def _schema(self, name: str, schema: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._w.register_schema(name, "jsonschema", json.dumps(schema).encode())
        return sid

    def _json_channel(self, key: str, kind: str) -> int:
        ck = (key, kind)
        cid = self._channels.get(ck)
        if cid is None:
            if kind == "rejected":
                sid = self._schema("dnpg.rejected", REJECTED_SCHEMA)
                topic = f"{key}#rejected"
            else:
                sid = self._schema(f"dnpg.{kind}", message_schema(kind))
                topic = key
            cid = self._channels[ck] = self._w.register_channel(topic, "json", sid, {"key": key, "kind": kind})
        return cid

    def _raw_channel(self, key: str, field: str, t: pr.Tensor) -> int:
        ck = (key, field, t.dtype, tuple(t.shape))
        cid = self._channels.get(ck)
        if cid is None:
            cid = self._channels[ck] = self._w.register_channel(
                f"{key}#{field}", RAW_ENCODING, 0,
                {"key": key, "field": field, "dtype": t.dtype, "shape": json.dumps(list(t.shape))})
        return cid

    # -- messages ------------------------------------------------------------------------
    def full(self, rnd: int) -> bool:
        """Keep the full parameter vectors (theta_i, W_i) of this round's theta messages?"""
        if self.record == "all" or rnd % self.every == 0:
            return True
        return self.rounds is not None and rnd >= self.rounds - 1

    def add(self, key: str, msg: pr.Header, size: int, log_ns: int, pub_ns: int | None = None) -> None:
        """One valid message (already decoded and checked against its key)."""
        pub_ns = log_ns if pub_ns is None else pub_ns
        if type(msg) is pr.WMsg:
            return self._add_W(key, msg, size, log_ns, pub_ns)
        if type(msg) is pr.WLog:
            return self._add_wlog(key, msg, size, log_ns, pub_ns)
        vec = VECTOR_FIELDS.get(msg.kind, ())
        keep = bool(vec) and self.full(msg.round)
        doc: dict[str, Any] = {}
        for name in type(msg).model_fields:
            v = getattr(msg, name)
            if isinstance(v, pr.Tensor):
                d = tensor_json(v, values=name not in vec)
                if name in vec:
                    d["stored"] = keep
                doc[name] = d
            else:
                doc[name] = finite(v) if isinstance(v, (float, list, dict)) else v  # NaN/inf: null in JSON
        doc["wire_bytes"] = size
        seq = msg.seq & 0xFFFFFFFF
        self._w.add_message(self._json_channel(key, msg.kind), log_ns,
                            json.dumps(doc, separators=(",", ":")).encode(), pub_ns, seq)
        tot = self._counted(key, size, msg.kind)
        if keep:
            for name in vec:
                t = getattr(msg, name)
                self._w.add_message(self._raw_channel(key, name, t), log_ns, t.data, pub_ns, seq)
                tot["stored"] += 1

    def _add_W(self, key: str, msg: pr.WMsg, size: int, log_ns: int, pub_ns: int) -> None:
        """``add`` for a W message (almost all the traffic: T_c per agent per round), as cheap as it can be: the
        JSON document from a template, the digest xxh3-128 (a 46 KB W_i(t) in ~3 us; sha256 takes ~30 us, which
        made the recorder cost a quarter of the run's CPU)."""
        t = msg.W
        keep = self.record == "all"  # sample: a per-step W_i(t) keeps its digest and norm, never its vector
        self._W_record(key, msg.v, msg.run, msg.sender, t.shape, *pr.W_summary(t.data), keep, msg.round, msg.step,
                       msg.seq, size, log_ns, pub_ns)
        if keep:
            self._w.add_message(self._raw_channel(key, "W", t), log_ns, t.data, pub_ns, msg.seq & 0xFFFFFFFF)
            self.totals[key]["stored"] += 1

    def _W_record(self, key: str, v: int, run: str, sender: str, shape: list[int], norm: float, digest: str,
                  keep: bool, rnd: int, step: int, seq: int, size: int, log_ns: int, pub_ns: int) -> None:
        head = self._W_head.get((sender, tuple(shape)))
        if head is None:
            head = self._W_head[(sender, tuple(shape))] = (
                f'{{"v":{v},"run":{json.dumps(run)},"sender":{json.dumps(sender)},"kind":"W",'
                f'"W":{{"dtype":"<f8","shape":{json.dumps(list(shape))},')
        doc = (f'{head}"norm":{norm if math.isfinite(norm) else "null"},"xxh3_128":"{digest}",'
               f'"stored":{"true" if keep else "false"}}},"round":{rnd},"step":{step},"seq":{seq},'
               f'"wire_bytes":{size}}}')
        self._w.add_message(self._json_channel(key, "W"), log_ns, doc.encode(), pub_ns, seq & 0xFFFFFFFF)
        self._counted(key, size, "W")

    def _add_wlog(self, key: str, msg: pr.WLog, size: int, log_ns: int, pub_ns: int) -> None:
        """A sender's log of its W messages (dnpg.net.wlog): one W record per entry, on the W message's own key, as
        the record of the message itself would be (log_time = publish_time = the sender's clock at its put); then
        the WLog itself, summarised (its entries are those records). ``--record all`` takes the W stream off the wire
        (every vector): there the entries are not written again."""
        if self.record == "sample":
            i = routes.agent_of(msg.sender)
            for k, ns in enumerate(msg.pub_ns):
                self._W_record(self.keys.W(i, msg.phases[k]), msg.v, msg.run, msg.sender, msg.shape, msg.norms[k],
                               msg.digests[k], False, msg.rounds[k], msg.steps[k], msg.seqs[k], msg.wire_bytes[k], ns,
                               ns)
        doc = {"v": msg.v, "run": msg.run, "sender": msg.sender, "kind": "wlog", "round": msg.round, "step": msg.step,
               "seq": msg.seq, "entries": len(msg.rounds), "wire_bytes": size}
        self._w.add_message(self._json_channel(key, "wlog"), log_ns, json.dumps(doc, separators=(",", ":")).encode(),
                            pub_ns, msg.seq & 0xFFFFFFFF)
        self._counted(key, size, "wlog")

    def add_rejected(self, key: str, payload: bytes, err: pr.ProtocolError, log_ns: int,
                     pub_ns: int | None = None) -> None:
        pub_ns = log_ns if pub_ns is None else pub_ns
        doc: dict[str, Any] = {"reason": err.reason, "detail": str(err)[:300], "wire_bytes": len(payload),
                               "payload_b64": base64.b64encode(payload[:REJECTED_PAYLOAD_MAX]).decode(),
                               "truncated": len(payload) > REJECTED_PAYLOAD_MAX}
        claimed = _claimed(payload)
        if claimed:
            doc["claimed"] = claimed
        seq = claimed.get("seq", 0) if isinstance(claimed.get("seq"), int) else 0
        self._w.add_message(self._json_channel(key, "rejected"), log_ns,
                            json.dumps(doc, separators=(",", ":")).encode(), pub_ns, seq & 0xFFFFFFFF)
        tot = self._counted(key, len(payload))
        tot["rejected"] += 1
        tot["rejected_bytes"] += len(payload)

    def _counted(self, key: str, size: int, kind: str | None = None) -> dict[str, int]:
        """One more message on ``key`` (of ``kind``; None: a rejected payload) in the totals; its key's totals."""
        tot = self.totals[key]
        tot["count"] += 1
        tot["bytes"] += size
        if kind is not None:
            tot["kind"] = kind
        self.count += 1
        return tot

    def add_payload(self, key: str, payload: bytes, log_ns: int, pub_ns: int | None = None) -> pr.Header | None:
        """Decode, check and log one payload as received; returns the message (None if rejected)."""
        try:
            msg = pr.decode(payload)
            routes.check(self.keys, key, msg)
        except pr.ProtocolError as e:
            self.add_rejected(key, payload, e, log_ns, pub_ns)
            return None
        self.add(key, msg, len(payload), log_ns, pub_ns)
        return msg

    # -- end -----------------------------------------------------------------------------
    def close(self) -> Path:
        """Write the totals and the summary section, fsync, rename to the final name (atomic)."""
        if self.closed:
            return self.path
        self.closed = True
        self._w.add_metadata("dnpg.totals", {"messages": str(self.count),
                                             "keys": json.dumps(dict(self.totals), sort_keys=True)})
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.partial, self.path)
        try:
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
        return self.path


def _claimed(payload: bytes) -> dict:
    """Header fields a rejected payload claims (best effort, scalars only)."""
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return {}
    if not isinstance(data, dict):
        return {}
    out = {}
    for k in ("kind", "sender", "run"):
        if isinstance(data.get(k), str):
            out[k] = data[k][:64]
    for k in ("round", "step", "seq"):
        v = data.get(k)
        if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63:
            out[k] = v
    return out


class BusTap:
    """A tap for :class:`dnpg.bus.Bus` (serial mode): logs every delivered message.

    Payloads are message objects (sizes from the real codec) or, with ``wire=True``, encoded bytes
    (decoded and checked like on Zenoh)."""

    def __init__(self, mlog: McapLog):
        self.log = mlog

    def __call__(self, key: str, payload) -> None:
        now = time.time_ns()
        if isinstance(payload, (bytes, bytearray, memoryview)):
            self.log.add_payload(key, bytes(payload), now, now)
        else:
            self.log.add(key, payload, len(pr.encode(payload)), now, now)


def open_serial_log(run_dir: Path, run: str, record: str, every: int, rounds: int) -> McapLog | None:
    """The log of a ``dnpg sim`` run (None for ``record == "off"``)."""
    if record == "off":
        (Path(run_dir) / LOG_NAME).unlink(missing_ok=True)  # not a stale log of an earlier run in this directory
        return None
    return McapLog(Path(run_dir) / LOG_NAME, run=run, mode="serial", record=record, every=every, rounds=rounds,
                   publish_time="log_time (serial mode: delivery on the in-memory bus)")


def check_record_options(record: str, every: int) -> None:
    from dnpg.errors import UserError
    if record not in RECORD_MODES:
        raise UserError(f"--record {record!r}: expected one of {', '.join(RECORD_MODES)}")
    if every < 1:
        raise UserError(f"--record-every {every}: must be >= 1")
