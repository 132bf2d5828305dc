"""Typed, validated config sections: frozen dataclasses with declared ranges and choices.

Each package declares its own section with these helpers, e.g.::

    @dataclasses.dataclass(frozen=True)
    class SimConfig:
        num_envs: int = ranged(64, lo=1)
        impl: str = one_of("jax", ("jax", "warp"))

`check_section(obj, "sim")` then verifies every field's type, range and choice
and names the first bad one ("sim.num_envs: expected an int >= 1, got 0").
`arms_jax.config` composes the sections and parses overrides and files.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Optional, Sequence

from arms_jax.plumbing.errors import ConfigError, did_you_mean

_RANGE = "arms_range"
_CHOICES = "arms_choices"


def ranged(default: Any, lo: Optional[float] = None, hi: Optional[float] = None, *,
           lo_open: bool = False, hi_open: bool = False) -> Any:
    """A dataclass field whose numeric value must lie in [lo, hi] (open ends if asked)."""
    return dataclasses.field(default=default, metadata={_RANGE: (lo, hi, lo_open, hi_open)})


def one_of(default: Any, options: Sequence[Any]) -> Any:
    """A dataclass field whose value must be one of `options`."""
    return dataclasses.field(default=default, metadata={_CHOICES: tuple(options)})


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _is_optional(tp: Any) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def check_type(value: Any, tp: Any) -> bool:
    """Whether `value` is an instance of the annotation `tp` (int accepted for float; bool is not int)."""
    opt, inner = _is_optional(tp)
    if opt:
        return value is None or check_type(value, inner)
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp in (bool, str):
        return isinstance(value, tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(check_type(v, args[0]) for v in value)
        return len(args) == len(value) and all(check_type(v, a) for v, a in zip(value, args))
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return isinstance(value, tp)
    return isinstance(value, tp) if isinstance(tp, type) else True


def expected_text(f: dataclasses.Field, tp: Any) -> str:
    """Human description of what a field accepts."""
    md = f.metadata
    if _CHOICES in md:
        return "one of " + ", ".join(repr(o) for o in md[_CHOICES])
    text = f"a {_type_name(tp)}"
    if _RANGE in md:
        lo, hi, lo_open, hi_open = md[_RANGE]
        parts = []
        if lo is not None:
            parts.append(f"{'>' if lo_open else '>='} {lo}")
        if hi is not None:
            parts.append(f"{'<' if hi_open else '<='} {hi}")
        text += " " + " and ".join(parts)
    return text


def field_types(cls: type) -> dict[str, Any]:
    """Resolved annotations of a dataclass type."""
    return typing.get_type_hints(cls)


def check_section(obj: Any, section: str) -> None:
    """Validate every field of the dataclass `obj`; raise ConfigError naming `section.field`.

    After the per-field checks, the section's own `validate()` (if any) runs for
    cross-field rules.
    """
    hints = field_types(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        tp = hints[f.name]
        name = f"{section}.{f.name}"
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            check_section(v, name)
            continue
        if not check_type(v, tp):
            raise ConfigError(f"{name}: expected {expected_text(f, tp)}, got {v!r}")
        md = f.metadata
        if _CHOICES in md and v not in md[_CHOICES]:
            raise ConfigError(f"{name}: expected {expected_text(f, tp)}, got {v!r}"
                              + (did_you_mean(v, map(str, md[_CHOICES])) if isinstance(v, str) else ""))
        if _RANGE in md and v is not None:
            lo, hi, lo_open, hi_open = md[_RANGE]
            bad = (lo is not None and (v <= lo if lo_open else v < lo)) or \
                  (hi is not None and (v >= hi if hi_open else v > hi))
            if bad:
                raise ConfigError(f"{name}: expected {expected_text(f, tp)}, got {v!r}")
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
