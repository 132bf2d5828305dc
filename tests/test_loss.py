"""The training loss: each term against a float64 NumPy reference built from the model's logits and
the labels, masking of padding samples, normalisation, context dropout and the policy ablations."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import context as ctx
from models import arms_model
from tests.train_fixtures import make_dataset, tiny_cfg
from train import batch as B
from train import loss as loss_lib
from train import normalize
from train.data import Loader

N = 4


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    data = make_dataset(tmp_path_factory.mktemp("loss_data"), ticks=30)
    cfg = tiny_cfg(**{"train.context_dropout": "0.0"})
    with Loader(data, cfg.data, batch_size=N, seed=1) as loader:
        batches = [next(loader) for _ in range(6)]
        tables = B.make_tables(loader.vocab, cfg.data.history, cfg.policy)
    # A batch with a recall query whose target is in memory, a guard, and a padding sample.
    batch = next(b for b in batches if (b["labels"]["recall_target"] >= 0).any())
    batch = {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in batch.items()}
    batch["valid"][-1] = False
    rng = np.random.default_rng(0)
    stats = {k: normalize.NormStats(mean=np.zeros(14, np.float32), std=np.ones(14, np.float32),
                                    q01=rng.uniform(-1, 0, 14).astype(np.float32),
                                    q99=rng.uniform(0.5, 2, 14).astype(np.float32)) for k in B.NORM_KEYS}
    params = arms_model.init(jax.random.PRNGKey(0), cfg.model)
    weights = loss_lib.weights_of(cfg.train)
    mcfg = cfg.model

    @jax.jit
    def run(batch, stats):
        total, metrics = loss_lib.batch_loss(params, mcfg, tables, weights, jax.random.PRNGKey(7), batch, stats, 0.0)

        def logits(s):
            s = B.normalize_sample(s, stats)
            images, cm = B.camera_images(mcfg, s["rgb"], s["frame_mask"])
            vis, vm = arms_model.encode_images(params, mcfg, images, cm)
            mem = B.memory_entries(tables, s, jax.random.PRNGKey(0))
            q, qm, _ = B.recall_query(s)
            return {"gate": arms_model.gate_logits(params, mcfg, vis, vm, s["instr_ids"], s["instr_mask"]),
                    **arms_model.state_logits(params, mcfg, vis, vm, s["proprio"]),
                    "retrieval": arms_model.retrieval_logits(params, mcfg, q, qm, mem["tokens"], mem["mask"],
                                                             mem["valid"], mem["time"])}
        return total, metrics, jax.vmap(logits)(batch)

    return dict(cfg=cfg, tables=tables, batch=batch, stats=stats, run=run, weights=weights)


def _np_xent(logits, label):
    z = logits.astype(np.float64)
    lse = np.log(np.exp(z - z.max(-1, keepdims=True)).sum(-1)) + z.max(-1)
    return lse - np.take_along_axis(z, label[..., None], -1)[..., 0]


def _np_bce(x, y):
    x = x.astype(np.float64)
    return np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0) - x * y


def test_head_terms_match_a_float64_reference(setup):
    b, lab = setup["batch"], setup["batch"]["labels"]
    total, m, lg = jax.device_get(setup["run"](b, setup["stats"]))
    valid = b["valid"]
    # gate: BCE per active guard slot against trigger[guard_id].
    g = b["instr_guard"]
    w = valid[:, None] & b["instr_valid"] & (b["instr_kind"] == 1) & (g >= 0) & (g < lab["trigger"].shape[1])
    y = np.take_along_axis(lab["trigger"], np.clip(g, 0, 2), 1).astype(np.float64)
    assert w.sum() > 0
    np.testing.assert_allclose(m["gate"], (_np_bce(lg["gate"], y) * w).sum() / w.sum(), rtol=1e-5)
    # primitive CE per arm; collision BCE; both over valid samples.
    np.testing.assert_allclose(m["primitive"], _np_xent(lg["primitive"], lab["primitive"])[valid].mean(), rtol=1e-5)
    np.testing.assert_allclose(m["collision"], _np_bce(lg["collision"], lab["collision"])[valid].mean(), rtol=1e-5)
    # retrieval: CE toward the newest of the last C history entries holding the recall target.
    C = setup["tables"].memory_items
    obj, hv = b["hist_obj_id"][:, -C:], b["hist_valid"][:, -C:]
    has_q = (b["instr_valid"] & (b["instr_kind"] == 2)).any(1)
    terms, n = 0.0, 0
    for i in range(N):
        hit = np.flatnonzero(hv[i] & (obj[i] == lab["recall_target"][i]) & (lab["recall_target"][i] >= 0))
        if valid[i] and has_q[i] and len(hit):
            terms += _np_xent(lg["retrieval"][i], np.array(hit[-1]))
            n += 1
    assert n > 0, "fixture batch should supervise retrieval"
    np.testing.assert_allclose(m["retrieval"], terms / n, rtol=1e-5)
    # the total is the weighted sum of the terms.
    want = sum(setup["weights"][t] * float(m[t]) for t in loss_lib.TERMS)
    np.testing.assert_allclose(total, want, rtol=1e-6)
    assert m["mode"] > 0 and m["flow"] > 0


def test_padding_samples_change_nothing(setup):
    b = setup["batch"]
    _, m0, _ = setup["run"](b, setup["stats"])
    junk = {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in b.items()}
    junk["action"][-1] = 1e3
    junk["proprio"][-1] = -50.0
    junk["rgb"][-1] = 255 - junk["rgb"][-1]
    for k in junk["labels"]:
        junk["labels"][k][-1] = junk["labels"][k][0]
    _, m1, _ = setup["run"](junk, setup["stats"])
    for t in m0:
        np.testing.assert_allclose(m1[t], m0[t], rtol=1e-6, err_msg=t)


def test_actions_and_proprio_are_quantile_normalised(setup):
    """Mapping raw actions/proprio and their statistics through the same affine map leaves the
    loss unchanged (the model only sees normalised values); changing only the stats changes it."""
    b, st = setup["batch"], setup["stats"]
    scale, shift = 3.0, 0.7
    moved = dict(b, action=b["action"] * scale + shift, proprio=b["proprio"] * scale + shift)
    st2 = {k: s._replace(q01=s.q01 * scale + shift, q99=s.q99 * scale + shift) for k, s in st.items()}
    _, m0, _ = setup["run"](b, st)
    _, m1, _ = setup["run"](moved, st2)
    _, m2, _ = setup["run"](b, st2)
    for t in ("flow", "primitive", "collision", "total"):
        np.testing.assert_allclose(m1[t], m0[t], rtol=2e-4, err_msg=t)
    assert abs(float(m2["flow"]) - float(m0["flow"])) > 1e-3
    y = B.normalize_sample({"action": st["action"].q01[None], "proprio": st["proprio"].q99[None]}, st)
    np.testing.assert_allclose(y["action"], -1.0, atol=1e-5)
    np.testing.assert_allclose(y["proprio"], 1.0, atol=1e-5)


def _sample(batch):
    i = int(np.argmax(batch["hist_valid"].sum(1)))  # the sample with the most history
    return jax.tree.map(lambda x: jnp.asarray(x[i]), batch)


def _masked_by_segment(tables, s, drop):
    vis = jnp.ones((8, 4))
    mem = B.memory_entries(tables, s, jax.random.PRNGKey(0))
    c = B.build_context(tables, vis, jnp.ones((8,), bool), s, mem, drop)
    seg = np.asarray(c.segment_ids)
    mask = np.asarray(c.mask)
    return {k: bool(mask[seg == k].any()) for k in (ctx.SEG_IMAGE, ctx.SEG_INSTR, ctx.SEG_STATE, ctx.SEG_MEMORY)}


def test_context_dropout_and_policy_ablations_remove_whole_segments(setup):
    tables, s = setup["tables"], _sample(setup["batch"])
    key = jax.random.PRNGKey(0)
    full = _masked_by_segment(tables, s, B.drop_vector(tables, key, 0.0))
    assert all(full.values())
    gone = _masked_by_segment(tables, s, B.drop_vector(tables, key, 1.0))
    assert gone[ctx.SEG_IMAGE] and gone[ctx.SEG_INSTR] and not gone[ctx.SEG_STATE] and not gone[ctx.SEG_MEMORY]
    # With p = 0.5, over many keys each droppable segment goes independently about half the time.
    drops = np.array([np.asarray(B.drop_vector(tables, k, 0.5))[list(B.DROPPABLE)]
                      for k in jax.random.split(key, 400)])
    np.testing.assert_allclose(drops.mean(0), 0.5, atol=0.08)
    assert abs(np.corrcoef(drops.T)[0, 1]) < 0.15
    # Policy ablations are fixed drops, whatever the dropout.
    pol = dataclasses.replace(setup["cfg"].policy, memory_mode="none", embodied_state=False)
    t2 = B.make_tables({"verb": {"pick": 0}, "obj_class": {"cup": 0}}, 4, pol)
    abl = _masked_by_segment(t2, s, B.drop_vector(t2, key, 0.0))
    assert abl[ctx.SEG_INSTR] and not abl[ctx.SEG_STATE] and not abl[ctx.SEG_MEMORY]


def test_memory_modes_render_what_the_memory_keeps(setup):
    s = _sample(setup["batch"])
    cfg = setup["cfg"]
    vocab = {"verb": {"pick": 0, "place": 1, "stow": 2}, "obj_class": {"banana": 0, "carrot": 1, "cup": 2}}
    tabs = {m: B.make_tables(vocab, 4, dataclasses.replace(cfg.policy, memory_mode=m))
            for m in ("full", "no_agent_tags", "no_temporal_order")}
    full = B.memory_entries(tabs["full"], s, jax.random.PRNGKey(0))
    tags = B.memory_entries(tabs["no_agent_tags"], s, jax.random.PRNGKey(0))
    order = B.memory_entries(tabs["no_temporal_order"], s, jax.random.PRNGKey(1))
    from models import tokenizer as tok
    texts = [tok.decode(np.asarray(full["tokens"][i])) for i in range(4) if bool(full["valid"][i])]
    assert texts and all(("left arm" in t) or ("right arm" in t) for t in texts)
    assert full["time"] is not None and tags["time"] is None and order["time"] is None
    assert all("an arm" in tok.decode(np.asarray(tags["tokens"][i])) for i in range(4) if bool(tags["valid"][i]))
    # no_temporal_order holds the same entries, in another order.
    a = sorted(tok.decode(np.asarray(x)) for x in full["tokens"])
    b = sorted(tok.decode(np.asarray(x)) for x in order["tokens"])
    assert a == b
