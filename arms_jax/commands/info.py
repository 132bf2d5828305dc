"""`arms info`: versions, devices, MJX implementations, presets (and a model's size)."""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata as md
import json

HELP = "show versions, devices, available MJX impls and presets; --model PRESET prints parameter counts"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", metavar="PRESET", default=None,
                   help="print the parameter count of a model preset (via jax.eval_shape; nothing allocated)")
    p.add_argument("--json", action="store_true", help="machine-readable output")


def _version(dist: str) -> str:
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return "not installed"


def mjx_impls() -> dict[str, str]:
    """Which MJX backends can run here: {'jax': 'yes', 'warp': 'yes' | reason}."""
    out = {"jax": "yes"}
    try:
        importlib.import_module("warp")
        out["warp"] = "yes"
    except Exception as e:  # ImportError, or warp failing to initialise
        out["warp"] = f"no ({type(e).__name__}: install the 'warp' extra)"
    return out


def gather(model_preset: str | None = None) -> dict:
    """Everything `arms info` reports, as a dict."""
    import jax

    from arms_jax import config
    info = {
        "versions": {d: _version(d) for d in ("arms-jax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "brax",
                                               "mcap", "warp-lang", "numpy")},
        "devices": [f"{d.platform}:{getattr(d, 'device_kind', '')}:{d.id}" for d in jax.devices()],
        "mjx_impls": mjx_impls(),
        "presets": list(config.PRESET_NAMES),
        "sections": list(config.SECTIONS),
    }
    if model_preset is not None:
        from models.config import PRESETS
        from models.counts import count_params
        if model_preset not in PRESETS:
            from arms_jax.plumbing.errors import ConfigError, did_you_mean
            raise ConfigError(f"--model: expected one of {', '.join(PRESETS)}, got {model_preset!r}"
                              + did_you_mean(model_preset, PRESETS))
        info["model"] = {"preset": model_preset, "params": count_params(PRESETS[model_preset])}
    return info


def run(args: argparse.Namespace) -> int:
    info = gather(args.model)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print("ARMS-JAX")
    for k, v in info["versions"].items():
        print(f"  {k:<12} {v}")
    print(f"devices       {', '.join(info['devices'])}")
    print("MJX impls     " + ", ".join(f"{k}: {v}" for k, v in info["mjx_impls"].items()))
    print(f"presets       {', '.join(info['presets'])}")
    print(f"sections      {', '.join(info['sections'])}")
    if "model" in info:
        counts = info["model"]["params"]
        print(f"model {info['model']['preset']} parameters:")
        width = max(len(k) for k in counts)
        for k, v in counts.items():
            print(f"  {k:<{width}} {v:>15,}")
    return 0
