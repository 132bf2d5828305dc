"""openpi pi0.5 params -> ours, on synthetic trees with openpi's names (tests/data, from openpi's code).

The full-size check maps shapes only (jax.ShapeDtypeStruct leaves, nothing
allocated); value placement is checked on the tiny config with real arrays.
"""
from __future__ import annotations

import ast
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax.plumbing.errors import CheckpointError
from models import arms_model as M
from models import openpi_loader as OL
from models.config import PRESETS
from models.counts import OPENPI_SUBTREES, param_shapes

PATHS_FILE = Path(__file__).parent / "data" / "openpi_pi05_param_paths.txt"
ARMS_ONLY = tuple(s for s in M.SUBTREES if s not in OPENPI_SUBTREES)


def openpi_listing() -> dict[str, tuple[int, ...]]:
    """{path: shape} from openpi's 51 pi0.5 leaves ("path (d0, d1, ...) float32" per line)."""
    out = {}
    for line in PATHS_FILE.read_text().splitlines():
        path, rest = line.split(" ", 1)
        out[path] = tuple(ast.literal_eval(rest.rsplit(" ", 1)[0]))
    return out


def nest(flat: dict, nnx_values: bool = False) -> dict:
    """Flat {"a/b": leaf} -> nested dict as orbax restores it (optionally with nnx's "value" leaves)."""
    root: dict = {}
    for path, leaf in flat.items():
        *heads, last = path.split("/")
        node = root
        for h in heads:
            node = node.setdefault(h, {})
        node[last] = {"value": leaf} if nnx_values else leaf
    return {"params": root}


def shape_tree(listing, **changes):
    flat = {p: jax.ShapeDtypeStruct(changes.get(p, s), jnp.float32) for p, s in listing.items()}
    return flat


def test_full_pi05_tree_maps_with_no_gaps():
    cfg = PRESETS["pi05"]
    listing = openpi_listing()
    assert len(listing) == 51
    ours = param_shapes(cfg)
    params, report = OL.load_openpi(nest(shape_tree(listing), nnx_values=True), cfg, ours)
    assert report.ok and not report.unexpected and len(report.loaded) == 51, report.format()
    # Everything we keep from init is an ARMS head; every openpi-shaped leaf of ours was loaded.
    assert report.kept and all(p.split("/")[0] in ARMS_ONLY for p in report.kept)
    assert jax.tree.map(lambda a: a.shape, params) == jax.tree.map(lambda a: a.shape, ours)


def test_report_names_missing_unexpected_and_mis_shaped_keys():
    cfg = PRESETS["pi05"]
    listing = openpi_listing()
    flat = shape_tree(listing, **{"PaliGemma/llm/embedder/input_embedding": (257_152, 1024)})
    del flat["time_mlp_in/bias"]
    flat["PaliGemma/llm/layers/attn/lora_a/w"] = jax.ShapeDtypeStruct((18, 4), jnp.float32)
    with pytest.raises(CheckpointError, match="input_embedding: got \\(257152, 1024\\), expected \\(257152, 2048\\)"):
        OL.load_openpi(nest(flat), cfg, param_shapes(cfg))
    _, report = OL.load_openpi(nest(flat), cfg, param_shapes(cfg), strict=False)
    assert report.missing == ["time_mlp_in/bias"]
    assert report.unexpected == ["PaliGemma/llm/layers/attn/lora_a/w"]
    assert [m[0] for m in report.mis_shaped] == ["PaliGemma/llm/embedder/input_embedding"]
    assert "time_mlp/fc1/b" in report.kept and not report.ok
    text = report.format()
    assert "missing:    time_mlp_in/bias" in text and "unexpected: PaliGemma/llm/layers/attn/lora_a/w" in text


def test_values_land_in_the_right_places_on_tiny():
    """A tiny openpi-named tree with random values: known correspondences hold and the model runs."""
    cfg = PRESETS["tiny"]
    ours = param_shapes(cfg)
    rng = np.random.default_rng(0)
    flat = {}
    for rule in OL.rules():
        shape = rule.src_shape(tuple(OL._get(ours, rule.dst).shape))
        flat[rule.src] = rng.normal(size=shape).astype(np.float32) * 0.1
    assert set(flat) == set(openpi_listing())  # the rules cover exactly openpi's names
    init = jax.jit(M.init, static_argnums=1)(jax.random.key(0), cfg)
    params, report = OL.load_openpi(nest(flat), cfg, init)
    assert report.ok
    np.testing.assert_array_equal(params["llm"]["expert"]["layers"]["attn"]["q"],
                                  flat["PaliGemma/llm/layers/attn/q_einsum_1/w"])
    np.testing.assert_array_equal(params["llm"]["vlm"]["layers"]["attn"]["kv"],
                                  flat["PaliGemma/llm/layers/attn/kv_einsum/w"])
    np.testing.assert_array_equal(params["vit"]["pos"], flat["PaliGemma/img/pos_embedding"][0])
    np.testing.assert_array_equal(params["llm"]["expert"]["layers"]["mlp_norm"]["mod"]["w"],
                                  flat["PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/kernel"])
    np.testing.assert_array_equal(params["vit"]["layers"]["attn"]["out"]["w"],
                                  flat["PaliGemma/img/Transformer/encoderblock/MultiHeadDotProductAttention_0/out/kernel"])
    np.testing.assert_array_equal(params["time_mlp"]["fc2"]["b"], flat["time_mlp_out/bias"])
    np.testing.assert_array_equal(params["gate"]["logit"]["w"], init["gate"]["logit"]["w"])  # ARMS head kept
    imgs = jnp.zeros((cfg.num_cameras, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    out = M.decide(params, cfg, jax.random.key(1), imgs, jnp.ones(cfg.num_cameras, bool),
                   jnp.arange(4), jnp.ones(4, bool))
    assert np.all(np.isfinite(np.asarray(out["actions"])))


def test_read_orbax_params_roundtrip(tmp_path):
    import orbax.checkpoint as ocp
    tree = nest({"PaliGemma/llm/final_norm/scale": np.arange(4, dtype=np.float32),
                 "action_in_proj/bias": np.ones(3, np.float32)}, nnx_values=True)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(str(tmp_path / "params"), tree)
    flat = OL.flatten(OL.read_orbax_params(str(tmp_path / "params")))
    assert sorted(flat) == ["PaliGemma/llm/final_norm/scale", "action_in_proj/bias"]
    np.testing.assert_array_equal(flat["PaliGemma/llm/final_norm/scale"], np.arange(4))
    with pytest.raises(CheckpointError, match="orbax"):
        OL.read_orbax_params(str(tmp_path / "nope"))
