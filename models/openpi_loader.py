"""Map an openpi pi0.5 params tree onto this project's params, with a report of what did not fit.

openpi saves params with orbax as a nested dict (flax/nnx names, layers
stacked on a leading axis, expert weights with a `_1` suffix), e.g.
`PaliGemma/llm/layers/attn/q_einsum_1/w [18, 8, 1024, 256]`. Our layouts are
the same einsum layouts, so the mapping is a renaming plus one reshape (the
ViT position embedding drops its leading 1). The ARMS heads (gate,
state_head, retrieval, mode_head) do not exist in openpi and keep their
values from `init_params`.

    tree = read_orbax_params("/path/to/pi05_base/params")
    params, report = load_openpi(tree, PRESETS["pi05"], arms_model.init(key, cfg))
    print(report.format())

Leaves may be arrays or jax.ShapeDtypeStruct (then only shapes are mapped;
nothing is allocated), which is how the full-size mapping is checked.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import jax
import numpy as np

from arms_jax.plumbing.errors import CheckpointError
from models.config import ModelConfig

_IMG = "PaliGemma/img/"
_BLK = _IMG + "Transformer/encoderblock/"
_LLM = "PaliGemma/llm/"


def _identity(shape: tuple[int, ...]) -> tuple[int, ...]:
    return shape


@dataclasses.dataclass(frozen=True)
class Rule:
    """openpi path `src` -> our path `dst`; `src_shape(our_shape)` is the shape openpi stores."""
    src: str
    dst: str
    src_shape: Callable[[tuple[int, ...]], tuple[int, ...]] = _identity


def rules() -> list[Rule]:
    """Every openpi pi0.5 leaf and where it goes in arms_model params."""
    r = [Rule(_IMG + "embedding/kernel", "vit/patch/w"), Rule(_IMG + "embedding/bias", "vit/patch/b"),
         Rule(_IMG + "pos_embedding", "vit/pos", lambda s: (1,) + tuple(s)),
         Rule(_IMG + "Transformer/encoder_norm/scale", "vit/final_norm/scale"),
         Rule(_IMG + "Transformer/encoder_norm/bias", "vit/final_norm/bias"),
         Rule(_IMG + "head/kernel", "vit/head/w"), Rule(_IMG + "head/bias", "vit/head/b")]
    for src, dst in (("LayerNorm_0", "ln1"), ("LayerNorm_1", "ln2")):
        r += [Rule(f"{_BLK}{src}/{p}", f"vit/layers/{dst}/{p}") for p in ("scale", "bias")]
    for src, dst in (("Dense_0", "fc1"), ("Dense_1", "fc2")):
        r += [Rule(f"{_BLK}MlpBlock_0/{src}/kernel", f"vit/layers/mlp/{dst}/w"),
              Rule(f"{_BLK}MlpBlock_0/{src}/bias", f"vit/layers/mlp/{dst}/b")]
    for name in ("query", "key", "value", "out"):
        r += [Rule(f"{_BLK}MultiHeadDotProductAttention_0/{name}/kernel", f"vit/layers/attn/{name}/w"),
              Rule(f"{_BLK}MultiHeadDotProductAttention_0/{name}/bias", f"vit/layers/attn/{name}/b")]
    r += [Rule(_LLM + "embedder/input_embedding", "embed/table"),
          Rule(_LLM + "final_norm/scale", "llm/vlm/final_norm/scale"),
          Rule(_LLM + "final_norm_1/Dense_0/kernel", "llm/expert/final_norm/mod/w"),
          Rule(_LLM + "final_norm_1/Dense_0/bias", "llm/expert/final_norm/mod/b")]
    for suffix, stream in (("", "vlm"), ("_1", "expert")):
        lay = f"llm/{stream}/layers/"
        r += [Rule(f"{_LLM}layers/attn/q_einsum{suffix}/w", lay + "attn/q"),
              Rule(f"{_LLM}layers/attn/kv_einsum{suffix}/w", lay + "attn/kv"),
              Rule(f"{_LLM}layers/attn/attn_vec_einsum{suffix}/w", lay + "attn/out"),
              Rule(f"{_LLM}layers/mlp{suffix}/gating_einsum", lay + "mlp/gating"),
              Rule(f"{_LLM}layers/mlp{suffix}/linear", lay + "mlp/linear")]
        for src, dst in (("pre_attention_norm", "attn_norm"), ("pre_ffw_norm", "mlp_norm")):
            if stream == "vlm":
                r.append(Rule(f"{_LLM}layers/{src}/scale", lay + f"{dst}/scale"))
            else:  # adaRMS: the modulation Dense replaces the scale
                r += [Rule(f"{_LLM}layers/{src}_1/Dense_0/kernel", lay + f"{dst}/mod/w"),
                      Rule(f"{_LLM}layers/{src}_1/Dense_0/bias", lay + f"{dst}/mod/b")]
    for src, dst in (("action_in_proj", "action_in"), ("action_out_proj", "action_out"),
                     ("time_mlp_in", "time_mlp/fc1"), ("time_mlp_out", "time_mlp/fc2")):
        r += [Rule(f"{src}/kernel", f"{dst}/w"), Rule(f"{src}/bias", f"{dst}/b")]
    return r


# ----------------------------------------------------------------------------- trees

def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a/b/c": leaf}. openpi's wrappers are dropped: a top-level "params" key and
    nnx's trailing "value" keys."""
    if not prefix and set(tree) == {"params"}:
        tree = tree["params"]
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            if set(v) == {"value"} and not isinstance(v["value"], Mapping):
                out[prefix + str(k)] = v["value"]
            else:
                out.update(flatten(v, prefix + str(k) + "/"))
        else:
            out[prefix + str(k)] = v
    return out


def _set(tree: dict, path: str, value: Any) -> None:
    *heads, last = path.split("/")
    for h in heads:
        tree = tree[h]
    tree[last] = value


def _get(tree: Mapping, path: str) -> Any:
    for h in path.split("/"):
        tree = tree[h]
    return tree


def _copy_dicts(tree: Any) -> Any:
    return {k: _copy_dicts(v) for k, v in tree.items()} if isinstance(tree, Mapping) else tree


def _convert(leaf: Any, shape: tuple[int, ...]) -> Any:
    """openpi leaf -> our shape in float32 (shape-only leaves stay shape-only)."""
    if isinstance(leaf, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct(shape, np.float32)
    return np.asarray(leaf, np.float32).reshape(shape)


# ----------------------------------------------------------------------------- report

@dataclasses.dataclass
class LoadReport:
    loaded: list[str] = dataclasses.field(default_factory=list)      # openpi paths mapped
    missing: list[str] = dataclasses.field(default_factory=list)     # openpi paths we need, absent
    unexpected: list[str] = dataclasses.field(default_factory=list)  # openpi paths we do not know
    mis_shaped: list[tuple[str, tuple, tuple]] = dataclasses.field(default_factory=list)  # (path, got, expected)
    kept: list[str] = dataclasses.field(default_factory=list)        # our leaves left at init_params

    @property
    def ok(self) -> bool:
        return not (self.missing or self.mis_shaped)

    def format(self) -> str:
        lines = [f"openpi params: {len(self.loaded)} loaded, {len(self.missing)} missing, "
                 f"{len(self.unexpected)} unexpected, {len(self.mis_shaped)} mis-shaped; "
                 f"{len(self.kept)} of our leaves kept from init (ARMS heads or missing)"]
        lines += [f"  missing:    {p}" for p in self.missing]
        lines += [f"  mis-shaped: {p}: got {got}, expected {exp}" for p, got, exp in self.mis_shaped]
        lines += [f"  unexpected: {p}" for p in self.unexpected]
        return "\n".join(lines)


def load_openpi(tree: Mapping[str, Any], cfg: ModelConfig, init_params: Mapping[str, Any], *,
                strict: bool = True) -> tuple[dict, LoadReport]:
    """Map openpi's params `tree` onto a copy of `init_params` (our params for `cfg`).

    Returns (params, report). With strict, missing or mis-shaped openpi keys
    raise CheckpointError carrying the report; unexpected keys never do (they
    are listed). `cfg` must be the config `init_params` was built for (pi05
    for published pi0.5 weights).
    """
    flat = flatten(tree)
    params = _copy_dicts(init_params)
    report = LoadReport()
    used_dst = set()
    for rule in rules():
        ours = _get(init_params, rule.dst)
        expected = tuple(rule.src_shape(tuple(ours.shape)))
        if rule.src not in flat:
            report.missing.append(rule.src)
            continue
        got = tuple(np.shape(flat[rule.src])) if not isinstance(flat[rule.src], jax.ShapeDtypeStruct) \
            else tuple(flat[rule.src].shape)
        if got != expected:
            report.mis_shaped.append((rule.src, got, expected))
            continue
        _set(params, rule.dst, _convert(flat[rule.src], tuple(ours.shape)))
        report.loaded.append(rule.src)
        used_dst.add(rule.dst)
    known = {r.src for r in rules()}
    report.unexpected = sorted(p for p in flat if p not in known)
    report.kept = sorted(p for p in flatten(init_params) if p not in used_dst)
    if strict and not report.ok:
        raise CheckpointError(f"openpi params for model '{cfg.name}' do not fit:\n{report.format()}")
    return params, report


def read_orbax_params(path: str) -> dict:
    """Restore an orbax-saved params tree (e.g. openpi's `<checkpoint>/params`) as nested numpy arrays."""
    import os

    import orbax.checkpoint as ocp
    if not os.path.isdir(path):
        raise CheckpointError(f"{path}: expected an orbax checkpoint directory, found none")
    with ocp.PyTreeCheckpointer() as ckptr:
        meta = ckptr.metadata(path)
        meta_tree = getattr(meta, "item_metadata", meta)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), dict(meta_tree))
        return ckptr.restore(path, restore_args=restore_args)
