"""Reading a TOML file with the project's errors: a missing file or bad TOML is one error that names
the file (pipelines, calibrations, board specs, time offsets all read TOML the same way)."""

from __future__ import annotations

import tomllib
from pathlib import Path


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict:
    """The parsed file; `error(...)` naming the path (and `what` it should be) when it is missing or not TOML."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None
