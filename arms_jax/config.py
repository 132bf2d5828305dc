"""The run config: every section composed, named presets, dotted overrides, files.

    cfg = config.preset("small")                       # every section's `small`
    cfg = config.override(cfg, {"train.lr": "3e-4"})   # strings are parsed by field type
    cfg = config.load("run.yaml")                      # {preset: small, train: {lr: 3e-4}}
    config.save(cfg, run_dir / "config.json")          # and config.load(...) reads it back

Every entry point validates with `validate(cfg)`: an unknown key (with a
did-you-mean), a wrong type or an out-of-range value raises ConfigError naming
`section.field` and what was expected.
"""
from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path
from typing import Any, Mapping

from arms_jax.plumbing.errors import ConfigError, did_you_mean
from arms_jax.plumbing.rundir import atomic_write_text
from arms_jax.plumbing.sections import check_section, expected_text, field_types

# Composition is this module's job (DESIGN.md §1): each section is owned and
# defined by its package, and only this module sees them all.
from arms_jax.policy_config import PRESETS as _POLICY, PolicyConfig
from eval.config import PRESETS as _EVAL, EvalConfig
from models.config import PRESETS as _MODEL, ModelConfig
from sim_mjx.config import PRESETS as _SIM, STREAM_PRESETS as _STREAM, SimConfig, StreamConfig
from train.config import DATA_PRESETS as _DATA, PRESETS as _TRAIN, DataConfig, TrainConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything one run (rollout, dataset build, training, evaluation) is configured by."""
    preset: str = "tiny"
    model: ModelConfig = ModelConfig()
    sim: SimConfig = SimConfig()
    stream: StreamConfig = StreamConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    policy: PolicyConfig = PolicyConfig()


_SECTION_PRESETS: dict[str, Mapping[str, Any]] = {
    "model": _MODEL, "sim": _SIM, "stream": _STREAM, "data": _DATA,
    "train": _TRAIN, "eval": _EVAL, "policy": _POLICY,
}
PRESET_NAMES: tuple[str, ...] = ("tiny", "compact", "small", "base", "pi05")
SECTIONS: tuple[str, ...] = tuple(_SECTION_PRESETS)


def preset(name: str) -> RunConfig:
    """The run config whose every section is that section's preset `name`."""
    if name not in PRESET_NAMES:
        raise ConfigError(f"preset: expected one of {', '.join(PRESET_NAMES)}, got {name!r}"
                          + did_you_mean(name, PRESET_NAMES))
    return RunConfig(preset=name, **{s: p[name] for s, p in _SECTION_PRESETS.items()})


def validate(cfg: RunConfig) -> RunConfig:
    """Check every section's fields; return `cfg` unchanged or raise ConfigError."""
    if cfg.preset not in PRESET_NAMES:
        raise ConfigError(f"preset: expected one of {', '.join(PRESET_NAMES)}, got {cfg.preset!r}")
    for s in SECTIONS:
        check_section(getattr(cfg, s), s)
    return cfg


# ---------------------------------------------------------------- parsing

def _parse_scalar(text: str, tp: Any, name: str, f: dataclasses.Field) -> Any:
    """Parse a command-line string into the field's type."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union and type(None) in args:
        if text.lower() in ("none", "null", ""):
            return None
        tp = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    try:
        if tp is bool:
            low = text.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if tp is int:
            return int(text)
        if tp is float:
            return float(text)
        if tp is str:
            return text
        if origin is tuple:
            parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
            inner = args[0] if (len(args) == 2 and args[1] is Ellipsis) else None
            if inner is None:
                if len(parts) != len(args):
                    raise ValueError(text)
                return tuple(_parse_scalar(p.strip(), a, name, f) for p, a in zip(parts, args))
            return tuple(_parse_scalar(p.strip(), inner, name, f) for p in parts)
    except ValueError:
        raise ConfigError(f"{name}: expected {expected_text(f, tp)}, got {text!r}") from None
    return text


def _section_fields(section: str) -> dict[str, dataclasses.Field]:
    cls = type(getattr(RunConfig(), section))
    return {f.name: f for f in dataclasses.fields(cls)}


def _split_key(key: str) -> tuple[str, str]:
    if "." not in key:
        raise ConfigError(f"{key}: expected a dotted key section.field (sections: {', '.join(SECTIONS)})"
                          + did_you_mean(key, SECTIONS))
    section, field = key.split(".", 1)
    if section not in SECTIONS:
        raise ConfigError(f"{key}: unknown section {section!r}; expected one of {', '.join(SECTIONS)}"
                          + did_you_mean(section, SECTIONS))
    fields = _section_fields(section)
    if field not in fields:
        raise ConfigError(f"{key}: unknown field {field!r} of section {section!r}"
                          + did_you_mean(field, fields) + f"; fields: {', '.join(fields)}")
    return section, field


def override(cfg: RunConfig, overrides: Mapping[str, Any]) -> RunConfig:
    """Apply `{"section.field": value}` (strings parsed by the field's type) and validate."""
    changes: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        section, field = _split_key(key)
        f = _section_fields(section)[field]
        tp = field_types(type(getattr(cfg, section)))[field]
        if isinstance(value, str) and tp is not str:
            value = _parse_scalar(value, tp, key, f)
        elif isinstance(value, list):
            value = tuple(value)
        changes.setdefault(section, {})[field] = value
    new = dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **kv) for s, kv in changes.items()})
    return validate(new)


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) for JSON/YAML."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(d: Mapping[str, Any], *, source: str = "config") -> RunConfig:
    """A RunConfig from a nested dict: start from `d["preset"]` (default tiny), apply the rest.

    Unknown sections or fields are errors, naming `source` (e.g. the file).
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"{source}: expected a mapping of sections, got {type(d).__name__}")
    base = preset(d.get("preset", "tiny"))
    flat: dict[str, Any] = {}
    for section, body in d.items():
        if section == "preset":
            continue
        if section not in SECTIONS:
            raise ConfigError(f"{source}: unknown section {section!r}; expected one of {', '.join(SECTIONS)}"
                              + did_you_mean(section, SECTIONS))
        if not isinstance(body, Mapping):
            raise ConfigError(f"{source}: {section}: expected a mapping of fields, got {body!r}")
        for k, v in body.items():
            flat[f"{section}.{k}"] = v
    try:
        return override(base, flat)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def load(path: str | os.PathLike) -> RunConfig:
    """Read a YAML or JSON run config (a saved `config.json` of any artifact works too)."""
    p = Path(path)
    if p.is_dir():
        p = p / "config.json"
    if not p.exists():
        raise ConfigError(f"{p}: config file not found")
    text = p.read_text()
    try:
        if p.suffix in (".yaml", ".yml"):
            import yaml
            d = yaml.safe_load(text) or {}
        else:
            d = json.loads(text)
    except Exception as e:  # yaml.YAMLError / json.JSONDecodeError
        raise ConfigError(f"{p}: does not parse as {'YAML' if p.suffix in ('.yaml', '.yml') else 'JSON'}: {e}") from None
    return from_dict(d, source=str(p))


def save(cfg: RunConfig, path: str | os.PathLike) -> Path:
    """Write the resolved config as JSON (atomically) beside an artifact."""
    return atomic_write_text(path, json.dumps(to_dict(cfg), indent=2, sort_keys=True) + "\n")


def parse_override_args(argv: list[str]) -> dict[str, str]:
    """`["--train.lr", "3e-4", "--sim.num_envs=8"]` -> {"train.lr": "3e-4", "sim.num_envs": "8"}.

    Raises ConfigError for anything that is not a `--section.field value` pair.
    """
    out: dict[str, str] = {}
    i = 0
    while i < len(argv):
        a = argv[i]
        if not a.startswith("--") or "." not in a:
            raise ConfigError(f"unrecognized argument {a!r}: expected an option of this command or "
                              f"a config override --section.field VALUE (sections: {', '.join(SECTIONS)})")
        key = a[2:]
        if "=" in key:
            key, val = key.split("=", 1)
        else:
            if i + 1 >= len(argv):
                raise ConfigError(f"{key}: expected a value after --{key}")
            val, i = argv[i + 1], i + 1
        _split_key(key)
        out[key] = val
        i += 1
    return out


def resolve(preset_name: str | None = None, config_file: str | None = None,
            overrides: Mapping[str, Any] | None = None) -> RunConfig:
    """Preset (default tiny) or a config file (which names its own preset), then overrides.

    Naming a preset that disagrees with the file's is an error rather than a guess.
    """
    if config_file:
        cfg = load(config_file)
        if preset_name is not None and preset_name != cfg.preset:
            raise ConfigError(f"--preset: {config_file} was resolved from preset {cfg.preset!r}, "
                              f"got --preset {preset_name!r}; drop one of them")
    else:
        cfg = preset(preset_name or "tiny")
    return override(cfg, overrides or {})
