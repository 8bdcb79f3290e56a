"""The JSON form of the message log's records: the JSON Schema of every kind (what Foxglove shows) and a tensor's
summary (digest, norm, small tensors' values). The file layout is described in :mod:`dnpg.msglog.recorder`."""
from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np

from dnpg.wire import protocol as pr


_TENSOR_SCHEMA = {
    "title": "Tensor", "type": "object",
    "description": "a tensor of the message, summarised; the raw float64 bytes of a stored parameter "
                   "vector are on channel <key>#<field> (encoding raw-f64le)",
    "properties": {
        "dtype": {"type": "string", "enum": ["<f8", "<i8"]},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "norm": {"type": "number", "description": "L2 norm of all entries"},
        "sha256": {"type": "string", "description": "sha256 of the raw little-endian bytes (C order); every tensor "
                                                   "but the per-step W_i(t) of W messages"},
        "xxh3_128": {"type": "string", "description": "W messages: xxh3-128 of the raw little-endian bytes (C order)"},
        "stored": {"type": "boolean", "description": "parameter vector: raw bytes kept on <key>#<field>"},
        "values": {"type": "array", "description": "small tensors only: the entries, nested in shape order"},
    },
    "required": ["dtype", "shape", "norm"],
}
REJECTED_SCHEMA = {
    "title": "dnpg.rejected", "type": "object",
    "description": "a payload on this key that failed decoding or validation (dnpg.wire.protocol.decode / dnpg.wire.routes.check)",
    "properties": {
        "reason": {"type": "string", "description": "ProtocolError reason: msgpack, version, schema, shape, "
                                                   "nonfinite, size, run, sender"},
        "detail": {"type": "string"},
        "wire_bytes": {"type": "integer"},
        "payload_b64": {"type": "string", "description": "the payload as received (first 64 KiB), base64"},
        "truncated": {"type": "boolean"},
        "claimed": {"type": "object", "description": "header fields the payload claimed (kind, sender, round, "
                                                     "step, seq), when it was a msgpack map"},
    },
    "required": ["reason", "wire_bytes"],
}


def message_schema(kind: str) -> dict:
    """JSON Schema of the JSON form of one message kind (what Foxglove shows)."""
    if kind == "wlog":  # logged as a summary: its entries are W records on the W keys
        return {"title": "dnpg.wlog", "type": "object", "description": "a sender's log of its W messages "
                "(dnpg.net.wlog); each entry is a W record on its key", "properties": {
                    **{f: {"type": "integer"} for f in ("v", "round", "step", "seq", "entries", "wire_bytes")},
                    **{f: {"type": "string"} for f in ("run", "sender", "kind")}}}
    s = pr.KINDS[kind].model_json_schema()
    if "Tensor" in s.get("$defs", {}):
        s["$defs"]["Tensor"] = _TENSOR_SCHEMA
    s["properties"]["wire_bytes"] = {"type": "integer", "description": "size of the encoded message on the bus"}
    s["title"] = f"dnpg.{kind}"
    s.pop("additionalProperties", None)
    return s


def finite(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, list):
        return [finite(v) for v in x]
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    return x


def tensor_json(t: pr.Tensor, values: bool) -> dict:
    arr = np.frombuffer(t.data, t.dtype)
    if t.dtype != "<f8":
        arr = arr.astype("<f8")
    d = {"dtype": t.dtype, "shape": list(t.shape), "norm": math.sqrt(float(arr.dot(arr))),
         "sha256": hashlib.sha256(t.data).hexdigest()}
    if values:
        d["values"] = arr.reshape(t.shape).tolist()
    return d
