"""What every sans-IO core emits: ``Out(key, message)``, numbered by a per-sender sequence."""
from __future__ import annotations

from dataclasses import dataclass

from dnpg.wire import protocol as pr


@dataclass(frozen=True)
class Out:
    key: str
    msg: pr.Header


class Emitter:
    """Builds this sender's messages: run id, sender and the next sequence number filled in.

    Messages a core builds are trusted and not re-validated here (``model_construct``); every
    receiving Zenoh shell (and serial mode with ``wire=True``) decodes and validates them.
    """

    def __init__(self, run: str, sender: str):
        self.keys = pr.Keys(run)
        self.sender = sender
        self.seq = 0

    def _reject(self, reason: str) -> list[Out]:
        """Count a message that decoded fine but does not fit this core (``self.rejected``: the shell's counter)."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return []

    def _out(self, key: str, cls: type[pr.Header], **fields) -> Out:
        self.seq += 1
        return Out(key, cls.model_construct(run=self.keys.run, sender=self.sender, seq=self.seq, **fields))
