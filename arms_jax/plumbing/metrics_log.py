"""Append-only JSONL metrics: one JSON object per line, flushed per record."""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def _plain(x: Any) -> Any:
    """Convert numpy / jax scalars and arrays to JSON-able Python values (NaN -> None)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        a = np.asarray(x)
        return _plain(a.item()) if a.ndim == 0 else _plain(a.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return _plain(float(x))
    return x


class JsonlWriter:
    """Writes metric records to `path`, one line each, with a wall-clock `time` field.

    Use as a context manager or call `close()`. Lines are flushed as written so a
    killed run keeps every finished record.
    """

    def __init__(self, path: str | os.PathLike, mode: str = "a"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, mode, encoding="utf-8")

    def write(self, record: dict[str, Any] | None = None, **fields: Any) -> None:
        rec = {"time": time.time(), **(record or {}), **fields}
        self._f.write(json.dumps(_plain(rec), sort_keys=False) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def read_jsonl(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Yield the records of a JSONL file; a torn last line (killed writer) is skipped."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue
