"""The config system: presets, overrides, files, and every error path."""
from __future__ import annotations

import dataclasses
import json

import pytest

from arms_jax import config
from arms_jax.plumbing.errors import ConfigError


@pytest.mark.parametrize("name", config.PRESET_NAMES)
def test_every_preset_is_valid_and_named(name):
    cfg = config.validate(config.preset(name))
    assert cfg.preset == name
    assert cfg.model.name == name


def test_configs_are_frozen_and_hashable():
    cfg = config.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.lr = 1.0  # type: ignore[misc]
    assert hash(cfg) == hash(config.preset("tiny"))


@pytest.mark.parametrize("name", config.PRESET_NAMES)
def test_json_round_trip(tmp_path, name):
    cfg = config.override(config.preset(name), {"train.lr": "3e-4", "train.seed": "7"})
    path = config.save(cfg, tmp_path / "config.json")
    assert config.load(path) == cfg
    assert config.load(tmp_path) == cfg  # a run directory works too


def test_yaml_file_with_preset_and_fields(tmp_path):
    (tmp_path / "run.yaml").write_text("preset: small\ntrain:\n  lr: 0.001\n  steps: 12\n")
    cfg = config.load(tmp_path / "run.yaml")
    assert cfg.preset == "small" and cfg.train.lr == 0.001 and cfg.train.steps == 12
    assert cfg.model == config.preset("small").model


def test_overrides_parse_by_field_type():
    cfg = config.override(config.preset("tiny"), {
        "train.lr": "3e-4", "train.steps": "5", "policy.embodied_state": "false", "sim.impl": "warp"})
    assert cfg.train.lr == pytest.approx(3e-4) and isinstance(cfg.train.lr, float)
    assert cfg.train.steps == 5 and cfg.policy.embodied_state is False and cfg.sim.impl == "warp"
    # typed values (from a file) pass through; ints are accepted where floats are expected
    assert config.override(cfg, {"train.lr": 1}).train.lr == 1


def test_override_args_parsing():
    got = config.parse_override_args(["--train.lr", "3e-4", "--sim.num_envs=8"])
    assert got == {"train.lr": "3e-4", "sim.num_envs": "8"}


@pytest.mark.parametrize("overrides, needle", [
    ({"train.lrr": "1"}, "did you mean 'lr'"),
    ({"trian.lr": "1"}, "did you mean 'train'"),
    ({"lr": "1"}, "expected a dotted key"),
    ({"train.lr": "fast"}, "train.lr: expected a float > 0.0, got 'fast'"),
    ({"train.lr": "-1"}, "train.lr: expected a float > 0.0"),
    ({"train.steps": "2.5"}, "train.steps: expected a int >= 0"),
    ({"train.steps": True}, "train.steps: expected a int"),
    ({"sim.impl": "wrap"}, "did you mean 'warp'"),
    ({"policy.embodied_state": "maybe"}, "policy.embodied_state: expected a bool"),
    ({"data.val_fraction": "1.0"}, "data.val_fraction: expected a float >= 0.0 and < 1.0"),
    ({"policy.memory_mode": "no_tags"}, "expected one of 'full'"),
])
def test_override_errors_name_field_and_expectation(overrides, needle):
    with pytest.raises(ConfigError) as e:
        config.override(config.preset("tiny"), overrides)
    assert needle in str(e.value)


def test_unknown_preset_suggests():
    with pytest.raises(ConfigError, match="did you mean 'small'"):
        config.preset("smal")


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ConfigError, match="bad.json: does not parse as JSON"):
        config.load(tmp_path / "bad.json")
    (tmp_path / "bad.yaml").write_text("train: [unclosed")
    with pytest.raises(ConfigError, match="does not parse as YAML"):
        config.load(tmp_path / "bad.yaml")
    (tmp_path / "unknown.json").write_text(json.dumps({"trainn": {"lr": 1e-3}}))
    with pytest.raises(ConfigError, match=r"unknown.json: unknown section 'trainn'.*did you mean 'train'"):
        config.load(tmp_path / "unknown.json")
    (tmp_path / "field.json").write_text(json.dumps({"train": {"learning_rate": 1e-3}}))
    with pytest.raises(ConfigError, match=r"field.json: train.learning_rate: unknown field"):
        config.load(tmp_path / "field.json")
    (tmp_path / "notmap.json").write_text(json.dumps({"train": 3}))
    with pytest.raises(ConfigError, match="expected a mapping of fields"):
        config.load(tmp_path / "notmap.json")


def test_resolve_order_and_conflict(tmp_path):
    path = config.save(config.preset("small"), tmp_path / "c.json")
    cfg = config.resolve(None, str(path), {"train.steps": "3"})
    assert cfg.preset == "small" and cfg.train.steps == 3
    with pytest.raises(ConfigError, match="--preset"):
        config.resolve("tiny", str(path))
    assert config.resolve("base").preset == "base"
