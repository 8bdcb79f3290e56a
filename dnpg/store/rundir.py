"""The run directory: config.toml, metrics.jsonl, summary.json, processes.json, logs/, checkpoints/.

Everything that finished is kept: files are written atomically (temp, fsync, rename) and
metrics rows are appended and flushed one by one.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from dnpg.model.config import Scenario
from dnpg.errors import UserError
from dnpg.store.atomic import atomic_write  # noqa: F401  (here for its many callers)


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


class RunDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)

    def create(self, scenario: Scenario) -> "RunDir":
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"--out {self.path}: exists and is not a directory")
        try:
            (self.path / "logs").mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--out {self.path}: cannot create the run directory ({e.strerror})") from None
        atomic_write(self.path / "config.toml", scenario.to_toml())
        (self.path / "metrics.jsonl").write_text("")
        return self

    def append_rows(self, rows: list[dict]) -> None:
        if not rows:
            return
        with open(self.path / "metrics.jsonl", "a") as f:
            for r in rows:
                f.write(json.dumps(_clean(r)) + "\n")
            f.flush()

    def append_lines(self, name: str, items: list[dict]) -> None:
        """Append JSON lines to ``name`` and flush (decisions.jsonl)."""
        with open(self.path / name, "a") as f:
            f.write("".join(json.dumps(_clean(x)) + "\n" for x in items))
            f.flush()

    def write_json(self, name: str, data) -> None:
        atomic_write(self.path / name, json.dumps(_clean(data), indent=2) + "\n")

    def read_json(self, name: str):
        return json.loads((self.path / name).read_text())

    def metrics(self) -> list[dict]:
        with open(self.path / "metrics.jsonl") as f:
            return [json.loads(line) for line in f if line.strip()]


def gap(J_star: float | None, J_initial: float | None, J_final: float | None) -> float | None:
    """(J* - J_final) / (J* - J_initial): 1 at the start, 0 at the optimum."""
    if J_star is None or J_initial is None or J_final is None or J_star == J_initial:
        return None
    return (J_star - J_final) / (J_star - J_initial)
