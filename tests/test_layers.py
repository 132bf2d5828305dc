"""models.layers against float64 NumPy references and algebraic properties."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from models import layers as L
from tests import np_reference as R

RTOL = 2e-5  # float32 JAX vs float64 NumPy


def rand(key, shape, scale=1.0):
    return jax.random.normal(jax.random.key(key), shape) * scale


def randomise(tree, seed=0, scale=0.3):
    """Replace every leaf with random values (zero inits would hide bugs)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape) * scale, jnp.float32), tree)


def close(a, b, rtol=RTOL, atol=1e-6):
    np.testing.assert_allclose(np.asarray(a, np.float64), b, rtol=rtol, atol=atol)


def test_dense_norms_match_numpy():
    x = rand(1, (5, 8))
    pd = randomise(L.dense_init(jax.random.key(0), 8, 3))
    close(L.dense(pd, x), R.dense(R.to_np(pd), np.asarray(x, np.float64)))
    pr = randomise(L.rmsnorm_init(8), 2)
    close(L.rmsnorm(pr, x), R.rmsnorm(R.to_np(pr), np.asarray(x, np.float64)))
    pl = randomise(L.layernorm_init(8), 3)
    close(L.layernorm(pl, x), R.layernorm(R.to_np(pl), np.asarray(x, np.float64)))
    pa = randomise(L.adarms_init(8, 6), 4)
    cond = rand(5, (6,))
    y, g = L.adarms(pa, x, cond)
    ry, rg = R.adarms(R.to_np(pa), np.asarray(x, np.float64), np.asarray(cond, np.float64))
    close(y, ry)
    close(g, rg)


def test_adarms_zero_init_is_plain_rmsnorm_with_closed_gate():
    x = rand(1, (4, 8))
    y, g = L.adarms(L.adarms_init(8, 6), x, rand(2, (6,)))
    close(y, R.rmsnorm({"scale": np.zeros(8)}, np.asarray(x, np.float64)))
    assert np.all(np.asarray(g) == 0.0)


def test_rope_matches_numpy_and_depends_only_on_relative_position():
    x = rand(1, (6, 3, 8))
    pos = jnp.array([0, 1, 2, 5, 9, 40])
    close(L.rope(x, pos), R.rope(np.asarray(x, np.float64), np.asarray(pos)), rtol=1e-5, atol=1e-5)
    q, k = rand(2, (1, 1, 8)), rand(3, (1, 1, 8))

    def score(m, n):
        return float(jnp.sum(L.rope(q, jnp.array([m])) * L.rope(k, jnp.array([n]))))
    assert score(7, 3) == pytest.approx(score(104, 100), rel=1e-4, abs=1e-5)
    assert score(7, 3) != pytest.approx(score(7, 5), rel=1e-3)
    # A rotation keeps vector norms.
    close(jnp.linalg.norm(L.rope(x, pos), axis=-1), np.linalg.norm(np.asarray(x, np.float64), axis=-1))


def test_grouped_attention_matches_numpy_per_head_loop():
    q, k, v = rand(1, (5, 4, 8)), rand(2, (7, 2, 8)), rand(3, (7, 2, 8))
    mask = jax.random.bernoulli(jax.random.key(4), 0.6, (5, 7)).at[:, 0].set(True)
    close(L.attend(q, k, v, mask), R.attend(*(np.asarray(a, np.float64) for a in (q, k, v)), np.asarray(mask)))


def test_fully_masked_attention_row_is_zero():
    q, k, v = rand(1, (2, 2, 4)), rand(2, (3, 1, 4)), rand(3, (3, 1, 4))
    out = np.asarray(L.attend(q, k, v, jnp.array([[False] * 3, [True, False, True]])))
    assert np.all(out[0] == 0.0) and np.all(np.isfinite(out)) and np.any(out[1] != 0.0)


def test_mqa_kv_cache_equals_full_causal_pass():
    p = L.mqa_init(jax.random.key(0), 16, 4, 1, 8)
    x = rand(1, (6, 16))
    pos = jnp.arange(6)
    causal = jnp.tril(jnp.ones((6, 6), bool))
    full, _ = L.mqa(p, x, pos, causal)
    _, cache = L.mqa(p, x[:4], pos[:4], causal[:4, :4])
    tail, kv = L.mqa(p, x[4:], pos[4:], causal[4:], kv_cache=cache)
    close(tail, np.asarray(full[4:], np.float64), rtol=1e-5)
    assert kv[0].shape == (6, 1, 8)


def test_mlps_and_vit_attention_match_numpy():
    x = rand(1, (5, 8))
    xn = np.asarray(x, np.float64)
    pg = randomise(L.geglu_init(jax.random.key(0), 8, 12))
    close(L.geglu(pg, x), R.geglu(R.to_np(pg), xn), rtol=5e-5)
    pm = randomise(L.mlp_init(jax.random.key(1), 8, 12), 1)
    close(L.mlp(pm, x), R.mlp(R.to_np(pm), xn), rtol=5e-5)
    ph = randomise(L.mha_init(jax.random.key(2), 8, 2), 2)
    close(L.mha(ph, x), R.mha(R.to_np(ph), xn), rtol=5e-5)


def test_sincos_embedding_matches_numpy():
    for t in (0.001, 0.3, 1.0):
        # Large arguments (t / 4e-3 periods) carry float32 phase error ~1e-4.
        close(L.sincos_embedding(jnp.float32(t), 16), R.sincos(t, 16), rtol=1e-5, atol=3e-4)


def test_scan_layers_equals_python_loop_and_remat_keeps_values_and_grads():
    stacked = L.stacked_init(lambda k: L.mlp_init(k, 8, 16), jax.random.key(0), 3)
    x = rand(1, (4, 8))

    def layer(h, lp, _):
        return h + L.mlp(lp, h), None

    def loop(p, h):
        for i in range(3):
            h = h + L.mlp(jax.tree.map(lambda a: a[i], p), h)
        return h

    def scanned(p, h, remat):
        return L.scan_layers(layer, p, h, remat=remat)[0]
    close(scanned(stacked, x, False), np.asarray(loop(stacked, x), np.float64), rtol=1e-5)
    g_plain = jax.grad(lambda p: scanned(p, x, False).sum())(stacked)
    g_remat = jax.grad(lambda p: scanned(p, x, True).sum())(stacked)
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_remat)):
        close(a, np.asarray(b, np.float64), rtol=1e-5)


def test_bfloat16_compute_keeps_float32_params_and_bf16_activations():
    p = L.geglu_init(jax.random.key(0), 8, 12)
    y = L.geglu(p, rand(1, (3, 8)).astype(jnp.bfloat16))
    assert y.dtype == jnp.bfloat16 and p["linear"].dtype == jnp.float32
    assert L.rmsnorm(L.rmsnorm_init(8), y).dtype == jnp.bfloat16
