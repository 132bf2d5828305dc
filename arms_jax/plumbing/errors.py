"""Error types of the project. Every message names the field or file and what was expected."""
from __future__ import annotations

import difflib
from typing import Any, Iterable


class ArmsError(Exception):
    """Base class of every error the project raises on purpose."""


class ConfigError(ArmsError, ValueError):
    """A config field is unknown, of the wrong type, or out of range."""


class DataError(ArmsError):
    """A dataset file is missing, truncated or corrupt."""


class CheckpointError(ArmsError):
    """A checkpoint is missing, corrupt, or belongs to another config."""


class SimError(ArmsError):
    """The simulated world was asked for something it cannot do."""


def is_device_oom(e: BaseException) -> bool:
    """True for XLA's out-of-memory runtime error (its type has no stable import path across jax versions)."""
    s = str(e)
    return "RESOURCE_EXHAUSTED" in s or "out of memory" in s.lower()


def did_you_mean(name: str, options: Iterable[str]) -> str:
    """' (did you mean 'x'?)' for the closest option, or '' when none is close."""
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def require(ok: bool, field: str, expected: str, got: Any, exc: type[ArmsError] = ConfigError) -> None:
    """Raise `exc` naming `field` unless `ok`: "<field>: expected <expected>, got <got!r>"."""
    if not ok:
        raise exc(f"{field}: expected {expected}, got {got!r}")
