"""Zenoh endpoints as dnpg accepts them on the command line: ``PROTO/HOST:PORT`` (the router process, the TLS
certificate's names and ``dnpg run`` / ``dnpg prepare`` all parse them here)."""
from __future__ import annotations

import re

from dnpg.errors import UserError

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def parse_endpoint(text: str) -> tuple[str, str, int]:
    """``tcp/10.0.0.1:7447`` -> ("tcp", "10.0.0.1", 7447); anything else is a one-line UserError."""
    m = _ENDPOINT.match(text.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise UserError(f"endpoint {text!r}: expected PROTO/HOST:PORT, e.g. tcp/0.0.0.0:7447")
    return m.group(1), m.group(2), int(m.group(3))


def local_connect(listen: str) -> str:
    """The endpoint a process on the router's own host connects to (a wildcard listen -> loopback)."""
    proto, host, port = parse_endpoint(listen)
    if host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
    return f"{proto}/{host}:{port}"
