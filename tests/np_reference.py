"""Float64 NumPy references of the models' math, written independently (loops, no shared code).

Used by tests/test_layers.py and tests/test_models.py. Params are the same
nested dicts as the JAX code, converted with `to_np`.
"""
from __future__ import annotations

import math

import numpy as np


def to_np(tree):
    """Nested dict of arrays -> same dict of float64 numpy arrays."""
    if isinstance(tree, dict):
        return {k: to_np(v) for k, v in tree.items()}
    return np.asarray(tree, np.float64)


def layer_slice(tree, i):
    """Layer i of a stacked params dict."""
    if isinstance(tree, dict):
        return {k: layer_slice(v, i) for k, v in tree.items()}
    return tree[i]


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def swish(x):
    return x / (1.0 + np.exp(-x))


def softmax(x, axis=-1):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def dense(p, x):
    y = x @ p["w"]
    return y + p["b"] if "b" in p else y


def rmsnorm(p, x):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + 1e-6) * (1.0 + p["scale"])


def adarms(p, x, cond):
    mod = dense(p["mod"], cond)
    w = x.shape[-1]
    scale, shift, gate = mod[:w], mod[w:2 * w], mod[2 * w:]
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + 1e-6) * (1.0 + scale) + shift, gate


def layernorm(p, x):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-6) * p["scale"] + p["bias"]


def rope(x, positions, max_wavelength=10_000.0):
    """x [T, N, H]: rotate pair (i, i + H/2) by angle pos / wavelength^(2i/H)."""
    t, n, h = x.shape
    out = np.empty_like(x)
    for ti in range(t):
        for i in range(h // 2):
            ang = positions[ti] / max_wavelength ** (2.0 * i / h)
            c, s = math.cos(ang), math.sin(ang)
            a, b = x[ti, :, i], x[ti, :, i + h // 2]
            out[ti, :, i] = a * c - b * s
            out[ti, :, i + h // 2] = b * c + a * s
    return out


def attend(q, k, v, mask):
    """q [Tq, N, H] (scaled), k/v [Tk, K, H], mask [Tq, Tk] -> [Tq, N, H]; query head n uses kv head n // (N/K)."""
    tq, n, h = q.shape
    group = n // k.shape[1]
    out = np.zeros((tq, n, h))
    for head in range(n):
        kh = head // group
        logits = q[:, head] @ k[:, kh].T
        logits = np.where(mask, logits, -1e30)
        probs = softmax(logits) * mask.any(axis=1, keepdims=True)  # a query that may see nothing gets 0
        out[:, head] = probs @ v[:, kh]
    return out


def geglu(p, x):
    g = p["gating"]
    return (gelu_tanh(x @ g[0]) * (x @ g[1])) @ p["linear"]


def mlp(p, x):
    return dense(p["fc2"], gelu_tanh(dense(p["fc1"], x)))


def mha(p, x):
    def proj(name):
        return np.einsum("tw,wnh->tnh", x, p[name]["w"]) + p[name]["b"]
    q, k, v = proj("query"), proj("key"), proj("value")
    q = q / math.sqrt(q.shape[-1])
    enc = attend(q, k, v, np.ones((x.shape[0], x.shape[0]), bool))
    return np.einsum("tnh,nhw->tw", enc, p["out"]["w"]) + p["out"]["b"]


def sincos(t, dim, min_period=4e-3, max_period=4.0):
    half = dim // 2
    out = np.zeros(dim)
    for i in range(half):
        period = min_period * (max_period / min_period) ** (i / (half - 1) if half > 1 else 0.0)
        out[i] = math.sin(2 * math.pi * t / period)
        out[half + i] = math.cos(2 * math.pi * t / period)
    return out


# ----------------------------------------------------------------------------- modules

def vit_encode(p, cfg, image):
    """image [S, S, 3] in [-1, 1] -> [P, width]; patches as an explicit strided convolution."""
    ps, n = cfg.patch_size, cfg.image_size // cfg.patch_size
    x = np.zeros((n * n, cfg.vit_width))
    for r in range(n):
        for c in range(n):
            patch = image[r * ps:(r + 1) * ps, c * ps:(c + 1) * ps, :]
            x[r * n + c] = np.einsum("ijc,ijco->o", patch, p["patch"]["w"]) + p["patch"]["b"]
    x = x + p["pos"]
    for i in range(cfg.vit_depth):
        lp = layer_slice(p["layers"], i)
        x = x + mha(lp["attn"], layernorm(lp["ln1"], x))
        x = x + mlp(lp["mlp"], layernorm(lp["ln2"], x))
    return dense(p["head"], layernorm(p["final_norm"], x))


def _norm(p, x, cond):
    if "mod" in p:
        return adarms(p, x, cond)
    return rmsnorm(p, x), None


def gemma_forward(p, cfg, xs, positions, mask, cond=None):
    """Multi-stream forward without cache: xs list (None = skipped) -> final-normed outputs."""
    names = [n for n, x in zip(("vlm", "expert"), xs) if x is not None]
    hs = [x for x in xs if x is not None]
    lens = [h.shape[0] for h in hs]
    for i in range(cfg.depth):
        qs, ks, vs, gates = [], [], [], []
        start = 0
        for n, h, t in zip(names, hs, lens):
            lp = layer_slice(p[n]["layers"], i)
            y, g = _norm(lp["attn_norm"], h, cond)
            pos = positions[start:start + t]
            q = np.einsum("tw,nwh->tnh", y, lp["attn"]["q"])
            k = np.einsum("tw,kwh->tkh", y, lp["attn"]["kv"][0])
            v = np.einsum("tw,kwh->tkh", y, lp["attn"]["kv"][1])
            qs.append(rope(q, pos, cfg.rope_max_wavelength) / math.sqrt(cfg.head_dim))
            ks.append(rope(k, pos, cfg.rope_max_wavelength))
            vs.append(v), gates.append(g)
            start += t
        enc = attend(np.concatenate(qs), np.concatenate(ks), np.concatenate(vs), mask)
        new, start = [], 0
        for n, h, g, t in zip(names, hs, gates, lens):
            lp = layer_slice(p[n]["layers"], i)
            a = np.einsum("tnh,nhw->tw", enc[start:start + t], lp["attn"]["out"])
            h = h + (a if g is None else a * g)
            y, g2 = _norm(lp["mlp_norm"], h, cond)
            m = geglu(lp["mlp"], y)
            new.append(h + (m if g2 is None else m * g2))
            start += t
        hs = new
    outs = {n: _norm(p[n]["final_norm"], h, cond)[0] for n, h in zip(names, hs)}
    return [outs.get("vlm"), outs.get("expert")]


def block_causal(ar, valid):
    t = len(ar)
    c = np.cumsum(ar)
    return np.array([[c[j] <= c[i] and valid[i] and valid[j] for j in range(t)] for i in range(t)])


def joint_velocity(p, cfg, prefix_x, prefix_mask, x_t, t):
    """Full model (prefix + action suffix in one pass) -> (prefix outputs, velocity [H, pad])."""
    tokens = dense(p["action_in"], x_t)
    cond = swish(dense(p["time_mlp"]["fc2"], swish(dense(p["time_mlp"]["fc1"], sincos(t, cfg.expert_width)))))
    h = cfg.action_horizon
    valid = np.concatenate([prefix_mask, np.ones(h, bool)])
    ar = np.concatenate([np.zeros(len(prefix_mask), bool), np.arange(h) == 0])
    positions = np.cumsum(valid) - 1
    outs = gemma_forward(p["llm"], cfg, [prefix_x, tokens], positions, block_causal(ar, valid), cond)
    return outs[0], dense(p["action_out"], outs[1])


def xattn(p, heads, queries, tokens, mask):
    width = queries.shape[-1]
    hd = width // heads
    kv = layernorm(p["kv_norm"], tokens)
    q = dense(p["q"], layernorm(p["q_norm"], queries)).reshape(-1, heads, hd) / math.sqrt(hd)
    k = dense(p["k"], kv).reshape(-1, heads, hd)
    v = dense(p["v"], kv).reshape(-1, heads, hd)
    m = np.broadcast_to(mask[None, :], (queries.shape[0], tokens.shape[0]))
    h = queries + dense(p["out"], attend(q, k, v, m).reshape(-1, width))
    return h + mlp(p["mlp"], layernorm(p["mlp_norm"], h))


def word_features(p, embeds, ids, mask, window, separators, byte_offset):
    """Loop form of heads.word_features: a byte's feature reads only the bytes of its own word."""
    sep_ids = {byte_offset + ord(c) for c in separators}
    in_word = np.array([bool(m) and i >= byte_offset and int(i) not in sep_ids for i, m in zip(ids, mask)])
    word = np.cumsum(~in_word)                          # same value along one word's bytes

    def conv(x, fc, k):
        out = np.zeros((len(x), fc["w"].shape[1]))
        for t in range(len(x)):
            if not in_word[t]:
                continue
            cols = []
            for o in range(-(k // 2), k // 2 + 1):
                j = t + o
                ok = 0 <= j < len(x) and in_word[j] and word[j] == word[t]
                cols.append(x[j] if ok else np.zeros(x.shape[1]))
            out[t] = gelu_tanh(dense(fc, np.concatenate(cols)))
        return out
    x = layernorm(p["norm"], embeds) * in_word[:, None]
    h = conv(conv(x, p["conv1"], window), p["conv2"], 3)
    return dense(p["out"], h) * in_word[:, None], in_word


def gate_logits_match(p, vis, vis_mask, guard_embeds, guard_ids, guard_mask, window, separators, byte_offset,
                      temperature, masked=-1e4, hard=False):
    """heads.gate_logits with gate_text "match": the soft maximum of the cosines of a guard word and a
    visual token; hard: "match_max", their maximum."""
    unit = lambda x: x / np.sqrt((x * x).sum(-1, keepdims=True) + 1e-6)  # noqa: E731
    v = unit(dense(p["vis"], layernorm(p["vis_norm"], vis)))[vis_mask]
    out = []
    for e, i, m in zip(guard_embeds, guard_ids, guard_mask):
        f, in_word = word_features(p["words"], e, i, m, window, separators, byte_offset)
        z = (unit(f)[in_word] @ v.T).ravel() / temperature
        if z.size:
            best = temperature * (z.max() + (0.0 if hard else np.log(np.exp(z - z.max()).sum())))
        else:                                       # nothing to match: every pair at the masked value
            best = temperature * (masked + (0.0 if hard else np.log(len(f) * len(vis))))
        out.append(best * np.exp(p["log_scale"]) + p["bias"])
    return np.array(out)


def gate_logits(p, cfg, vis, vis_mask, guard_embeds, guard_mask):
    pooled = np.stack([e[m].mean(0) if m.any() else np.zeros(e.shape[-1]) for e, m in zip(guard_embeds, guard_mask)])
    x = layernorm(p["text"]["norm"], pooled)
    query = dense(p["text"]["fc2"], gelu_tanh(dense(p["text"]["fc1"], x)))
    h = xattn(p["xattn"], cfg.head_heads, query, vis, vis_mask)
    return dense(p["logit"], layernorm(p["norm"], h))[:, 0]
