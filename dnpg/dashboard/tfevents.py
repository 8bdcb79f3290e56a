"""``dnpg export tensorboard RUN_DIR``: the metrics of a run as TensorBoard event files, with no dependency.

An event file is a sequence of TFRecords (uint64 length, masked CRC-32C of the length, the bytes, masked CRC-32C
of the bytes; little-endian) holding ``tensorflow.Event`` protobufs: the first carries ``file_version =
"brain.Event:2"``, every other one a ``Summary`` of scalar ``Value`` s (tag, simple_value) at ``step`` = the round.
Only the few protobuf fields those need are written (and read back by :func:`read_scalars`).
"""
from __future__ import annotations

import json
import socket
import struct
import time
from pathlib import Path

from dnpg.errors import UserError

_CRC_TABLE: list[int] = []
for _n in range(256):
    _c = _n
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1  # CRC-32C (Castagnoli), reflected
    _CRC_TABLE.append(_c)


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(v: int) -> bytes:
    out = bytearray()
    v &= (1 << 64) - 1
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _field(num: int, wire: int) -> bytes:
    return _varint(num << 3 | wire)


def _bytes_field(num: int, data: bytes) -> bytes:
    return _field(num, 2) + _varint(len(data)) + data


def event(wall_time: float, step: int, scalars: dict[str, float] | None = None, file_version: str | None = None) -> bytes:
    """One serialized Event: wall_time (1, double), step (2, int64), file_version (3) or summary (5)."""
    out = _field(1, 1) + struct.pack("<d", wall_time) + _field(2, 0) + _varint(step)
    if file_version is not None:
        out += _bytes_field(3, file_version.encode())
    if scalars:
        values = b"".join(_bytes_field(1, _bytes_field(1, tag.encode()) + _field(2, 5) + struct.pack("<f", v))
                          for tag, v in scalars.items())  # Summary.value (1): Value{tag (1), simple_value (2)}
        out += _bytes_field(5, values)
    return out


def record(data: bytes) -> bytes:
    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", _masked(head)) + data + struct.pack("<I", _masked(data))


def row_scalars(row: dict, J_star: float | None) -> dict[str, float]:
    """The scalars of one metrics row: J (and J*, the Monte Carlo half-width), the critic and actor measures,
    the live count, stalls, rejected messages and each agent's start-node forward probability."""
    out: dict[str, float] = {}
    for key, tag in (("J", "J/J"), ("J_half_width", "J/mc_half_width"), ("consensus_error", "critic/consensus_error"),
                     ("td_error", "critic/td_error"), ("grad_norm", "actor/grad_norm"), ("round_s", "time/round_s"),
                     ("stall_s", "time/stall_s")):
        if isinstance(row.get(key), (int, float)):
            out[tag] = float(row[key])
    if J_star is not None:
        out["J/J_star"] = float(J_star)
    out["faults/live_agents"] = float(len(row.get("live") or []))
    out["faults/isolated_agents"] = float(len(row.get("isolated") or []))
    out["faults/rejected_messages"] = float(sum((row.get("rejected") or {}).values()))
    for i, p in enumerate(row.get("forward_prob") or [], start=1):
        if isinstance(p, (int, float)):
            out[f"forward_prob/agent_{i}"] = float(p)
    return out


def export(run_dir: Path, out: Path | None = None) -> Path:
    """Write RUN_DIR's metrics.jsonl to OUT (default RUN_DIR/tensorboard) as one event file; returns its path."""
    run_dir = Path(run_dir)
    metrics = run_dir / "metrics.jsonl"
    if not metrics.is_file() or not (run_dir / "config.toml").is_file():
        raise UserError(f"{run_dir}: not a run directory (no config.toml and metrics.jsonl)")
    rows = []
    for n, line in enumerate(metrics.read_text().splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError:
                raise UserError(f"{metrics}: line {n} is not JSON") from None
    J_star = None
    for name, key in (("summary.json", "J_star"), ("status.json", "J_star")):
        try:
            J_star = J_star if J_star is not None else json.loads((run_dir / name).read_text()).get(key)
        except (OSError, ValueError):
            pass
    out = Path(out) if out is not None else run_dir / "tensorboard"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create it ({e.strerror})") from None
    t0 = (run_dir / "config.toml").stat().st_mtime  # the run directory was made when the run started
    path = out / f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.dnpg"
    with open(path, "wb") as f:
        f.write(record(event(t0, 0, file_version="brain.Event:2")))
        for r in rows:
            f.write(record(event(t0 + float(r.get("wall_s") or 0.0), int(r["round"]), row_scalars(r, J_star))))
    return path


# ---- reading back (tests; no TensorBoard needed) ----------------------------------------------------

def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    shift = v = 0
    while True:
        x = b[i]
        i += 1
        v |= (x & 0x7F) << shift
        shift += 7
        if not x & 0x80:
            return v, i


def _fields(b: bytes):
    i = 0
    while i < len(b):
        key, i = _read_varint(b, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(b, i)
        elif wire == 1:
            v, i = b[i:i + 8], i + 8
        elif wire == 5:
            v, i = b[i:i + 4], i + 4
        elif wire == 2:
            n, i = _read_varint(b, i)
            v, i = b[i:i + n], i + n
        else:
            raise ValueError(f"wire type {wire}")
        yield num, v


def read_scalars(path: Path) -> tuple[str | None, dict[str, list[tuple[int, float]]]]:
    """(file_version, {tag: [(step, value)]}) of an event file; every record's CRCs are checked."""
    data, i = Path(path).read_bytes(), 0
    version, out = None, {}
    while i < len(data):
        head = data[i:i + 8]
        (n,) = struct.unpack("<Q", head)
        if struct.unpack("<I", data[i + 8:i + 12])[0] != _masked(head):
            raise ValueError(f"bad length CRC at byte {i}")
        body = data[i + 12:i + 12 + n]
        if struct.unpack("<I", data[i + 12 + n:i + 16 + n])[0] != _masked(body):
            raise ValueError(f"bad data CRC at byte {i}")
        i += 16 + n
        step = 0
        for num, v in _fields(body):
            if num == 2:
                step = v
            elif num == 3:
                version = v.decode()
            elif num == 5:
                for vn, val in _fields(v):
                    if vn == 1:
                        f = dict(_fields(val))
                        out.setdefault(f[1].decode(), []).append((step, struct.unpack("<f", f[2])[0]))
    return version, out
