"""AdamW, schedules, clipping, decay masks, EMA, frozen subtrees and accumulation vs float64 NumPy."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax.plumbing.errors import ConfigError
from arms_jax.treepaths import named_leaves
from train.config import TrainConfig
from train.optim import decay_mask, ema_params, make_optimizer, schedule_lr

SHAPES = {
    "enc": {"proj": {"kernel": (3, 4), "bias": (4,)}, "norm": {"scale": (4,)}},
    "head": {"kernel": (4, 2), "bias": (2,)},
    "tok_embed": (5, 4),
}


def make_params(seed: int = 0):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s), jnp.float32), SHAPES,
                        is_leaf=lambda x: isinstance(x, tuple))


def grad_sequence(n: int, scales, seed: int = 1):
    rng = np.random.default_rng(seed)
    return [jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s) * sc, jnp.float32), SHAPES,
                         is_leaf=lambda x: isinstance(x, tuple)) for sc in scales[:n]]


def flat64(tree) -> dict[str, np.ndarray]:
    return {n: np.asarray(x, np.float64) for n, x in named_leaves(tree)}


def ref_lr(step, cfg):
    """The schedule written out in plain Python."""
    peak, w, T = cfg.lr, cfg.warmup_steps, cfg.steps
    end = peak * cfg.final_lr_frac
    if step < w:
        return peak * (step + 1) / w
    p = min(max((step - w) / (T - w), 0.0), 1.0)
    if cfg.schedule == "warmup_cosine":
        return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * p))
    if cfg.schedule == "linear":
        return peak + (end - peak) * p
    return peak


def ref_adamw(params, grads_seq, cfg, decays: set[str], frozen: set[str]):
    """Float64 AdamW over flat dicts; returns params, mu, nu, ema and per-step stats."""
    p = flat64(params)
    mu = {n: np.zeros_like(x) for n, x in p.items() if n not in frozen}
    nu = {n: np.zeros_like(x) for n, x in p.items() if n not in frozen}
    ema = {n: x.copy() for n, x in p.items() if n not in frozen}
    stats = []
    for step, grads in enumerate(grads_seq):
        g = {n: x for n, x in flat64(grads).items() if n not in frozen}
        lr = ref_lr(step, cfg)
        norm = math.sqrt(sum(float(np.sum(x * x)) for x in g.values()))
        clipped = cfg.clip_norm > 0 and norm > cfg.clip_norm
        if clipped:
            g = {n: x * cfg.clip_norm / norm for n, x in g.items()}
        t = step + 1
        for n in g:
            mu[n] = cfg.b1 * mu[n] + (1 - cfg.b1) * g[n]
            nu[n] = cfg.b2 * nu[n] + (1 - cfg.b2) * g[n] ** 2
            mhat = mu[n] / (1 - cfg.b1 ** t)
            vhat = nu[n] / (1 - cfg.b2 ** t)
            wd = cfg.weight_decay if n in decays else 0.0
            p[n] = p[n] - lr * (mhat / (np.sqrt(vhat) + cfg.eps) + wd * p[n])
            d = min(cfg.ema_decay, (1 + t) / (10 + t))        # the warm-up (train.optim.ema_decay_at)
            ema[n] = d * ema[n] + (1 - d) * p[n]
        stats.append((lr, norm, clipped))
    return p, mu, nu, ema, stats


BASE = TrainConfig(steps=12, lr=0.05, warmup_steps=3, final_lr_frac=0.1, b1=0.8, b2=0.9,
                   eps=1e-6, weight_decay=0.3, clip_norm=2.0, ema_decay=0.7)
DECAYS = {"enc/proj/kernel", "head/kernel"}   # what the documented rule must select


@pytest.mark.parametrize("kind, expected", [
    # warmup 4, total 12, peak 1, end 0.1: hand-evaluated values at steps 0, 3, 4, 6, 8, 12, 20
    ("warmup_cosine", [0.25, 1.0, 1.0, 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)), 0.55, 0.1, 0.1]),
    ("linear", [0.25, 1.0, 1.0, 0.775, 0.55, 0.1, 0.1]),
    ("constant", [0.25, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
])
def test_schedules_closed_form(kind, expected):
    got = [float(schedule_lr(s, kind=kind, peak=1.0, warmup=4, total=12, final_frac=0.1))
           for s in (0, 3, 4, 6, 8, 12, 20)]
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_decay_mask_rule():
    params = {
        "attn": {"q": {"kernel": jnp.zeros((4, 4)), "bias": jnp.zeros((4,))}},
        "final_norm": {"scale": jnp.zeros((4,))},
        "tok_embed": jnp.zeros((10, 4)),
        "img": {"pos_emb": jnp.zeros((1, 8, 4))},
        "pre_attention_norm_1": {"Dense_0": {"kernel": jnp.zeros((4, 12))}},
        "layers": {"bias": jnp.zeros((3, 4)), "w": jnp.zeros((3, 4, 4))},
        "gain": jnp.zeros((4,)),
        "skipped": None,
    }
    got = {n: m for n, m in named_leaves(decay_mask(params))}
    assert got == {
        "attn/q/bias": False, "attn/q/kernel": True, "final_norm/scale": False,
        "gain": False, "img/pos_emb": False, "layers/bias": False, "layers/w": True,
        "pre_attention_norm_1/Dense_0/kernel": True, "tok_embed": False,
    }


@pytest.mark.parametrize("schedule", ["warmup_cosine", "linear"])
def test_adamw_matches_float64_reference(schedule):
    cfg = dataclasses.replace(BASE, schedule=schedule)
    opt = make_optimizer(cfg)
    params = make_params()
    grads_seq = grad_sequence(6, [3.0, 0.1, 2.0, 0.05, 1.5, 0.2])
    state = opt.init(params)
    update = jax.jit(opt.update)
    got_stats = []
    for g in grads_seq:
        params, state, st = update(g, state, params)
        got_stats.append((float(st["lr"]), float(st["grad_norm"]), bool(st["clipped"])))
        assert bool(st["applied"])
    p, mu, nu, ema, ref_stats = ref_adamw(make_params(), grads_seq, cfg, DECAYS, set())
    clipped = [c for _, _, c in ref_stats]
    assert any(clipped) and not all(clipped), "the gradient scales must exercise both clip branches"
    for (lr, gn, c), (rlr, rgn, rc) in zip(got_stats, ref_stats):
        np.testing.assert_allclose([lr, gn], [rlr, rgn], rtol=1e-5)
        assert c == rc
    for got, ref in ((params, p), (state.mu, mu), (state.nu, nu), (state.ema, ema)):
        g = flat64(got)
        assert g.keys() == ref.keys()
        for n in ref:
            np.testing.assert_allclose(g[n], ref[n], rtol=2e-5, atol=1e-6, err_msg=n)
    assert int(state.step) == 6


def test_no_decay_leaves_differ_from_decayed_only_by_decay():
    """With zero gradients Adam's step is 0, so only decayed leaves move, by exactly lr*wd*p."""
    cfg = dataclasses.replace(BASE, schedule="constant", warmup_steps=0, clip_norm=0.0)
    opt = make_optimizer(cfg)
    params = make_params()
    zeros = jax.tree.map(jnp.zeros_like, params)
    new, _, _ = opt.update(zeros, opt.init(params), params)
    for n, x in flat64(new).items():
        before = flat64(params)[n]
        expect = before * (1 - cfg.lr * cfg.weight_decay) if n in DECAYS else before
        np.testing.assert_allclose(x, expect, rtol=1e-6, err_msg=n)


def test_frozen_subtree_gets_no_state_and_no_update():
    cfg = dataclasses.replace(BASE, frozen=("enc",))
    opt = make_optimizer(cfg)
    params = make_params()
    grads_seq = grad_sequence(4, [3.0, 0.1, 2.0, 0.05])
    state = opt.init(params)
    assert state.mu["enc"]["proj"]["kernel"] is None and state.ema["enc"]["norm"]["scale"] is None
    update = jax.jit(opt.update)
    for g in grads_seq:
        params, state, st = update(g, state, params)
    frozen = {n for n, _ in named_leaves(params) if n.startswith("enc/")}
    p, _, _, _, ref_stats = ref_adamw(make_params(), grads_seq, cfg, DECAYS, frozen)
    np.testing.assert_allclose(float(st["grad_norm"]), ref_stats[-1][1], rtol=1e-5)
    got = flat64(params)
    for n in p:
        np.testing.assert_allclose(got[n], p[n], rtol=2e-5, atol=1e-6, err_msg=n)
    for n in frozen:   # bit-identical to the initial values
        assert np.array_equal(got[n], flat64(make_params())[n])
    full = ema_params(state, params)
    assert np.array_equal(np.asarray(full["enc"]["proj"]["kernel"]), np.asarray(params["enc"]["proj"]["kernel"]))
    assert np.array_equal(np.asarray(full["head"]["kernel"]), np.asarray(state.ema["head"]["kernel"]))


def test_frozen_glob_forms_and_typo():
    params = make_params()
    for globs in (("enc",), ("enc/*",), ("enc/proj", "enc/norm/scale")):
        opt = make_optimizer(dataclasses.replace(BASE, frozen=globs))
        st = opt.init(params)
        assert [n for n, _ in named_leaves(st.mu)] == ["head/bias", "head/kernel", "tok_embed"]
    with pytest.raises(ConfigError, match="train.frozen: glob 'encoder' matches no parameter path"):
        make_optimizer(dataclasses.replace(BASE, frozen=("encoder",))).init(params)


def _linreg_loss(params, x, y):
    pred = jnp.tanh(x @ params["w"]["kernel"] + params["w"]["bias"]) @ params["out"]["kernel"]
    return jnp.mean((pred - y) ** 2)


def test_grad_accumulation_equals_big_batch():
    k, m, steps = 3, 4, 4
    rng = np.random.default_rng(3)
    params0 = {"w": {"kernel": jnp.asarray(rng.normal(size=(5, 6)), jnp.float32),
                     "bias": jnp.asarray(rng.normal(size=(6,)), jnp.float32)},
               "out": {"kernel": jnp.asarray(rng.normal(size=(6, 2)), jnp.float32)}}
    data = [(jnp.asarray(rng.normal(size=(k * m, 5)), jnp.float32),
             jnp.asarray(rng.normal(size=(k * m, 2)), jnp.float32)) for _ in range(steps)]
    grad = jax.jit(jax.grad(_linreg_loss))
    cfg = dataclasses.replace(BASE, batch_size=k * m, clip_norm=4.45)   # norms 5.6, 4.4, 4.5, 4.1

    big = make_optimizer(cfg)
    pb, sb = params0, big.init(params0)
    big_stats = []
    for x, y in data:
        pb, sb, st = jax.jit(big.update)(grad(pb, x, y), sb, pb)
        big_stats.append((float(st["grad_norm"]), bool(st["clipped"])))

    acc = make_optimizer(dataclasses.replace(cfg, grad_accum=k))
    pa, sa = params0, acc.init(params0)
    update = jax.jit(acc.update)
    applied, acc_stats = [], []
    for x, y in data:
        for i in range(k):
            before = pa
            pa, sa, st = update(grad(pa, x[i * m:(i + 1) * m], y[i * m:(i + 1) * m]), sa, pa)
            applied.append(bool(st["applied"]))
            if applied[-1]:
                acc_stats.append((float(st["grad_norm"]), bool(st["clipped"])))
            else:
                assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), pa, before))
    assert applied == [False, False, True] * steps
    assert int(sa.step) == steps and int(sa.micro) == 0
    # Adam is nearly scale-invariant, so the mean (not the sum) is pinned by the norm and clip pattern
    clipped = [c for _, c in big_stats]
    assert any(clipped) and not all(clipped), "clipping must be exercised both ways"
    assert [c for _, c in acc_stats] == clipped
    np.testing.assert_allclose([n for n, _ in acc_stats], [n for n, _ in big_stats], rtol=1e-5)
    for n, ref in flat64(pb).items():
        np.testing.assert_allclose(flat64(pa)[n], ref, rtol=1e-5, atol=1e-6, err_msg=n)


def test_config_rejects_accum_not_dividing_batch():
    from arms_jax.plumbing.sections import check_section
    with pytest.raises(ConfigError, match="train.grad_accum"):
        check_section(TrainConfig(batch_size=10, grad_accum=3), "train")


def test_state_owns_its_buffers_so_params_and_state_can_be_donated():
    """A train step donates params and opt_state; the EMA must not alias a param buffer."""
    cfg = dataclasses.replace(BASE, grad_accum=2, batch_size=4)
    opt = make_optimizer(cfg)
    params = make_params()
    state = opt.init(params)
    ptrs = {x.unsafe_buffer_pointer() for x in jax.tree.leaves(params)}
    assert not ptrs & {x.unsafe_buffer_pointer() for x in jax.tree.leaves(state)}
    update = jax.jit(opt.update, donate_argnums=(1, 2))
    grads = grad_sequence(1, [1.0])[0]
    for _ in range(4):
        params, state, st = update(grads, state, params)
    assert int(state.step) == 2 and bool(st["applied"])


def test_ema_decay_warms_up_then_holds():
    from train.optim import ema_decay_at
    t = jnp.array([1.0, 10.0, 100.0, 9991.0, 1e6])
    want = np.minimum(0.999, (1 + np.asarray(t)) / (10 + np.asarray(t)))
    np.testing.assert_allclose(np.asarray(ema_decay_at(0.999, t)), want, rtol=1e-6)
    assert float(ema_decay_at(0.999, jnp.float32(1))) == pytest.approx(2 / 11)
    assert float(ema_decay_at(0.999, jnp.float32(1e6))) == pytest.approx(0.999)
    assert float(ema_decay_at(0.5, jnp.float32(100))) == 0.5
