"""Per-process checkpoints: RUN_DIR/checkpoints/<role>-<id>.ckpt, written atomically each round.

A checkpoint is a msgpack map ``{"v", "run", "role", "state"}``; ``state`` is what the core's
``checkpoint()`` returns (numbers, strings, raw float64 bytes). It is written to a temporary file and
renamed over the old one, so a reader (a restarted process) sees the previous round's checkpoint or this
one, never a torn file. A checkpoint of another run is ignored.
"""
from __future__ import annotations

import logging
from pathlib import Path

import msgpack

from dnpg.store.rundir import atomic_write

log = logging.getLogger("dnpg.checkpoint")
VERSION = 1


class Checkpoints:
    def __init__(self, run_dir: Path, run: str, name: str):
        self.path = Path(run_dir) / "checkpoints" / f"{name}.ckpt"
        self.run, self.name = run, name
        self.written = 0

    def write(self, state: dict) -> None:
        data = msgpack.packb({"v": VERSION, "run": self.run, "role": self.name, "state": state}, use_bin_type=True)
        # no fsync: a checkpoint is what a restarted *process* resumes from, and the rename is atomic against its
        # death (the page cache outlives it); fsync would add ~0.6 ms to every round of every agent
        atomic_write(self.path, data, mode=0o600, fsync=False)
        self.written += 1

    def load(self) -> dict | None:
        """The last checkpoint of this run, or None (none yet, another run's, or unreadable)."""
        try:
            data = msgpack.unpackb(self.path.read_bytes(), raw=False, strict_map_key=False)
        except FileNotFoundError:
            return None
        except Exception as e:  # a corrupt file is not resumed from (atomic writes make this unlikely)
            log.warning("checkpoint %s unreadable (%s): starting fresh", self.path, type(e).__name__)
            return None
        if not isinstance(data, dict) or data.get("v") != VERSION or data.get("run") != self.run:
            return None
        return data.get("state")
