"""Reading a run's message log (RUN_DIR/messages.mcap, written by dnpg.msglog.recorder): records and channels."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from dnpg.errors import UserError

LOG_NAME = "messages.mcap"
RAW_ENCODING = "raw-f64le"
PREFIX = "dnpg/v1"

# ---- reading --------------------------------------------------------------------------------
@dataclass
class Rec:
    """One message of the bus as logged: its JSON form and any stored parameter vectors."""
    topic: str
    key: str
    kind: str            # message kind, or "rejected"
    log_ns: int
    pub_ns: int
    seq: int
    doc: dict
    vectors: dict = field(default_factory=dict)  # field -> flat float64 array (stored vectors only)

    @property
    def header(self) -> dict:
        """Header fields (for rejected messages: what the payload claimed)."""
        return self.doc.get("claimed", {}) if self.kind == "rejected" else self.doc


class Log:
    """An open messages.mcap: summary, metadata, and the records in file (= arrival) order."""

    def __init__(self, target: str | Path):
        from mcap.reader import make_reader
        target = Path(target)
        if target.is_file():
            path = target
        elif not target.is_dir():
            raise UserError(f"{target}: not a run directory")
        else:
            path = target / LOG_NAME
            if not path.is_file():
                if (target / (LOG_NAME + ".partial")).is_file():
                    raise UserError(f"{target}: only {LOG_NAME}.partial: the recorder did not finish the log "
                                    "(killed?); it has no summary section")
                if not (target / "config.toml").is_file():
                    raise UserError(f"{target}: not a run directory (no config.toml, no {LOG_NAME})")
                raise UserError(f"{target}: no {LOG_NAME} (was the run recorded with --record off?)")
        self.path, self.run_dir = path, path.parent
        self.size = path.stat().st_size
        self._f = open(path, "rb")
        try:
            self.reader = make_reader(self._f)
            self.summary = self.reader.get_summary()
            self.meta = {m.name: dict(m.metadata) for m in self.reader.iter_metadata()}
        except Exception as e:
            raise UserError(f"{path}: not a valid MCAP file ({type(e).__name__}: {str(e)[:120]})") from None
        if self.summary is None or self.summary.statistics is None:
            raise UserError(f"{path}: MCAP file without a summary section (unfinished?)")
        self.channels = self.summary.channels
        run = self.meta.get("dnpg.run", {}).get("run")
        if run is None:  # a log not written by dnpg: take the run from the first key
            topics = [c.topic for c in self.channels.values() if c.topic.startswith(PREFIX + "/")]
            run = topics[0].split("/")[2] if topics else ""
        self.run = run
        self.root = f"{PREFIX}/{run}"

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Log":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def rel(self, key: str) -> str:
        return key.removeprefix(self.root + "/")

    @property
    def json_channels(self) -> list:
        return [c for c in self.channels.values() if c.message_encoding == "json"]

    def keys(self) -> list[str]:
        return sorted({c.metadata.get("key", c.topic.split("#")[0]) for c in self.json_channels}, key=natural)

    def totals(self) -> dict[str, dict]:
        """Per key: count, bytes, rejected, stored (from the dnpg.totals record, else by scanning)."""
        raw = self.meta.get("dnpg.totals", {}).get("keys")
        if raw is not None:
            return json.loads(raw)
        out: dict[str, dict] = {}
        for r in self.records(vectors=False):
            t = out.setdefault(r.key, {"count": 0, "bytes": 0, "rejected": 0, "rejected_bytes": 0, "stored": 0,
                                       "kind": ""})
            t["count"] += 1
            t["bytes"] += int(r.doc.get("wire_bytes", 0))
            if r.kind == "rejected":
                t["rejected"] += 1
                t["rejected_bytes"] += int(r.doc.get("wire_bytes", 0))
            else:
                t["kind"] = r.kind
                t["stored"] += sum(1 for v in r.doc.values() if isinstance(v, dict) and v.get("stored"))
        return out

    def topics_for(self, keyexpr: str | None, vectors: bool) -> list[str] | None:
        """Channel topics of the keys matching ``keyexpr`` (``KEYEXPR#rejected``: only their rejected messages)."""
        chans = [c for c in self.channels.values() if vectors or c.message_encoding == "json"]
        if keyexpr is not None:
            from dnpg.wire.bus import key_matches
            expr, _, suffix = keyexpr.partition("#")
            chans = [c for c in chans if key_matches(expr, c.metadata.get("key", c.topic.split("#")[0]))]
            if suffix:
                chans = [c for c in chans if c.topic.endswith("#" + suffix)]
        return sorted({c.topic for c in chans})

    def records(self, keyexpr: str | None = None, vectors: bool = True) -> Iterator[Rec]:
        """Every logged message (matching ``keyexpr``) in file order, stored vectors attached."""
        topics = self.topics_for(keyexpr, vectors)
        if not topics:
            return
        pending: Rec | None = None
        for _schema, ch, m in self.reader.iter_messages(topics=topics, log_time_order=False):
            if ch.message_encoding == RAW_ENCODING:
                md = ch.metadata
                if pending is not None and pending.key == md.get("key") and pending.seq == m.sequence:
                    pending.vectors[md["field"]] = np.frombuffer(m.data, md.get("dtype", "<f8"))
                continue
            if ch.message_encoding != "json":
                continue
            if pending is not None:
                yield pending
            doc = json.loads(m.data)
            kind = ch.metadata.get("kind") or doc.get("kind", "?")
            pending = Rec(ch.topic, ch.metadata.get("key", ch.topic.split("#")[0]), kind, m.log_time,
                          m.publish_time, m.sequence, doc)
        if pending is not None:
            yield pending


def natural(s: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)]


def _open(run_dir: Path) -> Log:
    return Log(run_dir)


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"
