"""Reading a user's TOML file (a scenario, a topology): any problem is one line, never a traceback."""
from __future__ import annotations

import tomllib
from pathlib import Path

from dnpg.errors import UserError

def read_toml(path: str | Path, what: str) -> dict:
    """Parse a TOML file; unreadable, non-UTF-8 or invalid TOML is a one-line UserError."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise UserError(f"{path}: cannot read {what} file ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: {what} file is not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(" ".join(f"{path}: not valid TOML ({e})".split())) from None
