"""Attention implementations: the fused path (jax.nn.dot_product_attention) against the einsum reference.

On CPU the cuDNN kernel cannot run, so the fused wrapper (`layers.fused_attend`:
mask handling, fully masked rows, odd-length padding, GQA layout) is checked
with jax's "xla" implementation of the same call, at the layer and through the
whole model (joint pass, KV-cache decode, gradients). What differs on a GPU is
only the kernel behind the call; a trace-only test runs the real "cudnn" path
through the model with jax's cuDNN device checks stubbed, so shapes and
batching rules are exercised too.

Tolerances: float32 outputs within 1e-5 relative (the two formulations differ
only in summation order); bfloat16 within 2e-2 relative to the output's scale
(one or two bf16 ulps: both round probabilities to bf16 before the value
matmul).
"""
from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import check_section
from models import arms_model as M
from models import gemma
from models import layers as L
from models.config import PRESETS, ModelConfig
from models.counts import param_shapes

TOL = {jnp.float32: 1e-5, jnp.bfloat16: 2e-2}
HEADS = [(4, 1), (4, 2), (2, 2)]  # (query heads, kv heads): MQA, GQA, MHA


def rand(seed, shape, dtype=jnp.float32):
    return jax.random.normal(jax.random.key(seed), shape).astype(dtype)


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def fused_xla(q, k, v, mask=None):
    return L.fused_attend(q, k, v, mask, implementation="xla")


def qkv(tq, tk, n, kh, dtype, h=8):
    return rand(1, (tq, n, h), dtype) * 0.5, rand(2, (tk, kh, h), dtype), rand(3, (tk, kh, h), dtype)


@pytest.fixture
def fused_as_cudnn(monkeypatch):
    """Route impl="cudnn" to the fused wrapper on jax's XLA formulation (CPU has no cuDNN)."""
    monkeypatch.setattr(L, "cudnn_unsupported", lambda dtype, head_dim: None)
    real = L.fused_attend
    monkeypatch.setattr(L, "fused_attend", lambda q, k, v, mask=None, *, implementation="cudnn":
                        real(q, k, v, mask, implementation="xla"))


# ----------------------------------------------------------------------------- layer level

@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("n,kh", HEADS)
@pytest.mark.parametrize("tq,tk", [(6, 8), (5, 7)])  # even, and odd (padded inside fused_attend)
def test_fused_matches_einsum_with_padding_rows(dtype, n, kh, tq, tk):
    q, k, v = qkv(tq, tk, n, kh, dtype)
    mask = jax.random.bernoulli(jax.random.key(4), 0.6, (tq, tk)).at[:, 0].set(True)
    mask = mask.at[1].set(False).at[tq - 1].set(False)  # two padding queries: fully masked rows
    want, got = L.attend(q, k, v, mask), fused_xla(q, k, v, mask)
    assert got.shape == want.shape and got.dtype == want.dtype == dtype
    assert rel_err(got, want) < TOL[dtype]
    out = np.asarray(got.astype(jnp.float32))
    assert np.all(out[[1, tq - 1]] == 0.0) and np.all(np.isfinite(out))  # exactly 0, as attend
    assert rel_err(fused_xla(q, k, v), L.attend(q, k, v)) < TOL[dtype]  # no mask at all


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("n,kh", HEADS)
def test_fused_gradients_match_einsum_on_block_causal_mask(dtype, n, kh):
    # Prefix of 5 (the last one padding), suffix of 4 in one new block: the training mask.
    ar = jnp.array([0, 0, 0, 0, 0, 1, 0, 0, 0], bool)
    valid = jnp.array([1, 1, 1, 1, 0, 1, 1, 1, 1], bool)
    mask = gemma.block_causal_mask(ar, valid)
    q, k, v = qkv(9, 9, n, kh, dtype)
    w = rand(5, (9, n, 8))  # a fixed cotangent direction

    def loss(fn):
        return lambda q, k, v: (fn(q, k, v, mask).astype(jnp.float32) * w).sum()
    assert rel_err(fused_xla(q, k, v, mask), L.attend(q, k, v, mask)) < TOL[dtype]
    g_ref = jax.grad(loss(L.attend), argnums=(0, 1, 2))(q, k, v)
    g_new = jax.grad(loss(fused_xla), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g_new, g_ref):
        assert a.dtype == b.dtype and rel_err(a, b) < TOL[dtype] * 5  # grads sum more terms
    assert np.all(np.asarray(g_new[0][4].astype(jnp.float32)) == 0.0)  # a padding query gets no gradient


def test_fused_under_vmap_with_per_sample_masks():
    """The model vmaps single-sample layers; each sample has its own mask (its own padding)."""
    q, k, v = qkv(6, 6, 4, 1, jnp.float32)
    qb, kb, vb = (jnp.stack([a, a * 0.7 + 0.1]) for a in (q, k, v))
    masks = jnp.stack([jnp.tril(jnp.ones((6, 6), bool)), jnp.ones((6, 6), bool).at[2].set(False)])
    want = jax.vmap(L.attend)(qb, kb, vb, masks)
    got = jax.jit(jax.vmap(fused_xla))(qb, kb, vb, masks)
    assert rel_err(got, want) < 1e-5 and np.all(np.asarray(got[1, 2]) == 0.0)


def test_mqa_kv_cache_on_fused_path(fused_as_cudnn):
    p = L.mqa_init(jax.random.key(0), 16, 4, 1, 8)
    x, pos = rand(1, (7, 16)), jnp.arange(7)
    causal = jnp.tril(jnp.ones((7, 7), bool))
    ref, _ = L.mqa(p, x, pos, causal, impl="xla")
    full, _ = L.mqa(p, x, pos, causal, impl="cudnn")
    _, cache = L.mqa(p, x[:4], pos[:4], causal[:4, :4], impl="cudnn")
    tail, _ = L.mqa(p, x[4:], pos[4:], causal[4:], kv_cache=cache, impl="cudnn")
    assert rel_err(full, ref) < 1e-5 and rel_err(tail, ref[4:]) < 1e-5


# ----------------------------------------------------------------------------- whole model

def _model_case(cfg):
    params = jax.tree.map(lambda s: jnp.asarray(np.random.default_rng(0).normal(size=s.shape) * 0.15, jnp.float32),
                          param_shapes(cfg))
    k = jax.random.split(jax.random.key(1), 3)
    images = jax.random.uniform(k[0], (cfg.num_cameras, cfg.image_size, cfg.image_size, 3), minval=-1, maxval=1)
    tokens = jax.random.randint(k[1], (5,), 0, cfg.vocab_size)
    # Camera 1 masked and two padding tokens: fully masked query rows; prefix 2*16 + 5 = 37, joint 41 (odd).
    x, m = M.embed_prefix(params, cfg, images, jnp.array([True, False]), tokens, jnp.array([1, 1, 1, 0, 0], bool))
    x_t = jax.random.normal(k[2], (cfg.action_horizon, cfg.action_pad_dim))
    return params, x, m, x_t


def _run_model(cfg, params, x, m, x_t):
    joint = jax.jit(lambda p, x, xt: M.joint_forward(p, cfg, x, m, xt, jnp.float32(0.37)))
    out_p, v = joint(params, x, x_t)
    _, kv = jax.jit(lambda p, x: M.prefix_forward(p, cfg, x, m))(params, x)
    v_dec = jax.jit(lambda p, xt, kv: M.velocity(p, cfg, xt, jnp.float32(0.37), kv, m))(params, x_t, kv)
    actions = jax.random.normal(jax.random.key(3), (cfg.action_horizon, cfg.action_dim))
    grads = jax.jit(jax.grad(lambda p: M.flow_loss(p, cfg, jax.random.key(2), x, m, actions)[0]))(params)
    return out_p, v, v_dec, grads


# One of the four (dtype, heads) cases in the default run (GQA in bf16; the fp32 and MQA cases of the
# attention itself are covered above at layer level); all four with -m slow.
@pytest.mark.parametrize("dtype,n,kh", [("bfloat16", 4, 2), pytest.param("float32", 2, 1, marks=pytest.mark.slow),
                                        pytest.param("bfloat16", 2, 1, marks=pytest.mark.slow),
                                        pytest.param("float32", 4, 2, marks=pytest.mark.slow)])
def test_model_on_fused_path_matches_einsum(fused_as_cudnn, dtype, n, kh):
    """Joint pass, KV-cache decode and flow-loss gradients agree with the einsum path (vit included)."""
    base = dataclasses.replace(PRESETS["tiny"], dtype=dtype, num_heads=n, num_kv_heads=kh)
    params, x, m, x_t = _model_case(base)
    ref = _run_model(dataclasses.replace(base, attention_impl="xla"), params, x, m, x_t)
    L.attention_choices(reset=True)
    new = _run_model(dataclasses.replace(base, attention_impl="cudnn"), params, x, m, x_t)
    assert set(L.attention_choices(reset=True)) == {"cudnn"}  # every backbone/vit call took the fused path
    tol = TOL[jnp.dtype(dtype).type]
    for name, a, b in zip(("prefix_out", "velocity", "decoded_velocity"), new[:3], ref[:3]):
        assert rel_err(a, b) < tol, name
    assert rel_err(new[2], new[1]) < max(tol, 1e-5) * 2  # the KV-cache decode equals the joint pass
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(new[3]), jax.tree.leaves(ref[3])):
        assert rel_err(a, b) < tol * 5, jax.tree_util.keystr(path)
    # Padding tokens stay invisible on the fused path: changing one changes no velocity.
    cfg = dataclasses.replace(base, attention_impl="cudnn")
    pad = int(np.flatnonzero(~np.asarray(m))[-1])
    moved = _run_model(cfg, params, x.at[pad].add(5.0), m, x_t)
    np.testing.assert_allclose(np.asarray(moved[1]), np.asarray(new[1]), rtol=1e-6, atol=1e-6)


def test_cudnn_path_traces_through_model_with_device_checks_stubbed(monkeypatch):
    """The real impl="cudnn" call (jax's cuDNN primitive, its vmap and grad rules) traced on CPU.

    Nothing is compiled or run (CPU has no cuDNN): jax.eval_shape only traces,
    so this catches shape and batching-rule errors (e.g. the head-broadcast
    bias under vmap) before a GPU run would.
    """
    from jax._src.cudnn import fused_attention_stablehlo as C
    for name in ("check_cudnn_version", "check_compute_capability"):
        # jax is pinned (pyproject.toml): a moved internal means this check must be updated, not skipped
        assert hasattr(C, name), f"jax internals changed: no {name} in {C.__name__}; update this test's stubs"
    monkeypatch.setattr(C, "check_cudnn_version", lambda: 90800)
    monkeypatch.setattr(C, "check_compute_capability", lambda c: True)
    if hasattr(C, "is_cuda_compute_capability_equal"):
        monkeypatch.setattr(C, "is_cuda_compute_capability_equal", lambda c: False)
    monkeypatch.setattr(L, "_cuda_capability", lambda: (9, 0))
    cfg = dataclasses.replace(PRESETS["tiny"], dtype="bfloat16", attention_impl="cudnn", num_heads=4,
                              num_kv_heads=2)
    check_section(cfg, "model")
    ps = param_shapes(cfg)
    B, S = 3, cfg.image_size
    im = jax.ShapeDtypeStruct((B, cfg.num_cameras, S, S, 3), jnp.uint8)
    cm = jax.ShapeDtypeStruct((B, cfg.num_cameras), jnp.bool_)
    tk = jax.ShapeDtypeStruct((B, 5), jnp.int32)
    tm = jax.ShapeDtypeStruct((B, 5), jnp.bool_)
    act = jax.ShapeDtypeStruct((B, cfg.action_horizon, cfg.action_dim), jnp.float32)

    def loss(p, im, cm, tk, tm, a):
        def one(key, im, cm, tk, tm, a):
            x, m = M.embed_prefix(p, cfg, im, cm, tk, tm)
            return M.flow_loss(p, cfg, key, x, m, a)[0]
        return jax.vmap(one)(jax.random.split(jax.random.key(0), B), im, cm, tk, tm, a).mean()

    L.attention_choices(reset=True)
    grads = jax.eval_shape(jax.grad(loss), ps, im, cm, tk, tm, act)
    assert jax.tree.map(lambda g: g.shape, grads) == jax.tree.map(lambda s: s.shape, ps)
    decide = jax.vmap(lambda p, k, im, cm, tk, tm: M.decide(p, cfg, k, im, cm, tk, tm, 2)["actions"],
                      in_axes=(None, 0, 0, 0, 0, 0))
    out = jax.eval_shape(decide, ps, jax.random.split(jax.random.key(0), B), im, cm, tk, tm)
    assert out.shape == (B, cfg.action_horizon, cfg.action_dim)
    assert set(L.attention_choices(reset=True)) == {"cudnn"}


# ----------------------------------------------------------------------------- choosing

def test_auto_is_the_einsum_path_on_cpu_and_cudnn_here_is_a_clear_error():
    q, k, v = qkv(6, 6, 4, 1, jnp.bfloat16)
    mask = jnp.tril(jnp.ones((6, 6), bool))
    L.attention_choices(reset=True)
    np.testing.assert_array_equal(np.asarray(L.attention(q, k, v, mask, impl="auto")),
                                  np.asarray(L.attend(q, k, v, mask)))  # bit for bit
    assert L.attention_choices(reset=True) == {"xla": 1}
    assert L.resolve_attention("auto", jnp.float32, 64) == "xla"
    with pytest.raises(ConfigError, match=r"model\.attention_impl: 'cudnn' cannot run here: .*CUDA GPU"):
        L.attention(q, k, v, mask, impl="cudnn")
    with pytest.raises(ConfigError, match=r"model\.attention_impl: 'cudnn' .*bfloat16"):
        L.attention(q.astype(jnp.float32), k, v, mask, impl="cudnn")
    with pytest.raises(ConfigError, match=r"model\.attention_impl: expected one of auto, xla, cudnn"):
        L.attention(q, k, v, mask, impl="flash")


def test_auto_falls_back_with_a_warning_when_cudnn_does_not_compile(monkeypatch):
    """A GPU that passes the static rules but whose cuDNN call fails to compile: "auto" uses xla."""
    monkeypatch.setattr(L, "_cuda_capability", lambda: (9, 0))  # CPU pretends; the probe compile then fails
    q, k, v = qkv(6, 10, 4, 1, jnp.bfloat16, h=16)
    mask = jnp.ones((6, 10), bool).at[3].set(False)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        got = jax.jit(jax.vmap(lambda a, b, c, d: L.attention(a, b, c, d, impl="auto")))(
            q[None], k[None], v[None], mask[None])
    assert any("model.attention_impl=auto" in str(x.message) and "using 'xla'" in str(x.message) for x in w)
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(L.attend(q, k, v, mask)))


def test_config_rules_for_attention_and_remat_policy():
    check_section(ModelConfig(), "model")
    assert ModelConfig().attention_impl == "auto" and ModelConfig().remat_policy == "nothing"
    check_section(dataclasses.replace(PRESETS["base"], attention_impl="cudnn"), "model")
    with pytest.raises(ConfigError, match=r"model\.attention_impl: 'cudnn' needs model\.dtype='bfloat16'"):
        check_section(ModelConfig(attention_impl="cudnn"), "model")
    with pytest.raises(ConfigError, match=r"model\.attention_impl:.*model\.head_dim = 12"):
        check_section(ModelConfig(dtype="bfloat16", attention_impl="cudnn", head_dim=12), "model")
    with pytest.raises(ConfigError, match=r"model\.attention_impl"):
        check_section(ModelConfig(attention_impl="flash"), "model")
    with pytest.raises(ConfigError, match=r"model\.remat_policy"):
        check_section(ModelConfig(remat_policy="everything"), "model")


# ----------------------------------------------------------------------------- remat policies

@pytest.mark.parametrize("policy", [p if p == "dots_no_batch" else pytest.param(p, marks=pytest.mark.slow)
                                    for p in L.REMAT_POLICIES])
def test_remat_policies_keep_values_and_gradients(policy):
    cfg = dataclasses.replace(PRESETS["tiny"], attention_impl="xla")
    params, x, m, _ = _model_case(cfg)
    actions = jax.random.normal(jax.random.key(3), (cfg.action_horizon, cfg.action_dim))

    def grads(c):
        def loss(p):
            per = jax.vmap(lambda xx: M.flow_loss(p, c, jax.random.key(2), xx, m, actions)[0])
            return per(jnp.stack([x, x * 0.9])).mean()
        return jax.jit(jax.value_and_grad(loss))(params)
    l0, g0 = grads(cfg)
    l1, g1 = grads(dataclasses.replace(cfg, remat=True, remat_policy=policy))
    assert rel_err(l1, l0) < 1e-6
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)):
        assert rel_err(a, b) < 1e-5
    with pytest.raises(ConfigError, match="model.remat_policy"):
        L.remat_policy("all")
