"""What every module of the wire protocol shares: its version, the size cap of a message and the error a rejected
message raises (the message models and the msgpack codec: ``dnpg.wire.protocol``; the W frame: ``dnpg.wire.wframe``)."""
from __future__ import annotations

VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # without a problem to size them (see message_cap)


class ProtocolError(ValueError):
    """A received message was rejected; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
