"""The training loss reads what the policy reads: the training context equals the policy's own context
for the same stream and tick (the policy stepping through the stream), each loss term against a
float64 NumPy reference, padding, normalisation, frozen quantiles, context dropout."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import context as ctx
from arms_jax import decision, observation
from models import arms_model
from models import tokenizer as tok
from sim_mjx import objects, oracle, streams
from tests.train_fixtures import make_dataset, tiny_cfg
from train import batch as B
from train import dataset as ds
from train import loss as loss_lib
from train import mcap_io, normalize
from train.data import Loader

N = 4


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    data = make_dataset(tmp_path_factory.mktemp("loss_data"))
    cfg = tiny_cfg(**{"train.context_dropout": "0.0"})
    with Loader(data, cfg.data, batch_size=N, split=None, seed=1) as loader:
        batches = [next(loader) for _ in range(50)]
        spec, vocab, ids = loader.spec(), loader.vocab, loader.stream_ids
    tables = B.make_tables(vocab, cfg.policy, cfg.model, B.num_slots_of(spec))
    rng = np.random.default_rng(0)
    stats = {k: normalize.NormStats(mean=np.zeros(14, np.float32), std=np.ones(14, np.float32),
                                    q01=rng.uniform(-1, 0, 14).astype(np.float32),
                                    q99=rng.uniform(0.5, 2, 14).astype(np.float32)) for k in B.NORM_KEYS}
    params = B.init_params(tables, jax.random.PRNGKey(0), stats["action"])
    weights = loss_lib.weights_of(cfg.train)
    pol, mc = tables.policy, cfg.model

    @jax.jit
    def run(params, batch, stats):
        total, metrics = loss_lib.batch_loss(params, tables, weights, jax.random.PRNGKey(7), batch, stats, 0.0)

        def logits(s):  # the heads over the inference path: Policy.decide's prefix embedding + prefix_forward
            c, obj_start, p, obs = B.policy_forward(tables, params, s, jax.random.PRNGKey(0),
                                                    B.drop_vector(tables, jax.random.PRNGKey(0), 0.0))
            x = jnp.where(c.use_embed[:, None], c.embeds.astype(mc.compute_dtype),
                          arms_model.embed_tokens(params["model"], mc, c.tokens))
            out, _ = arms_model.prefix_forward(params["model"], mc, x, c.mask)
            target, _ = B.slot_target(s["labels"], obs.slot_uid)     # the pointer teacher-forced, as training
            dl = decision.decision_logits(params["decision"], out, c.mask, obj_start, obs.slot_uid >= 0,
                                          decision.slot_of_choice(target, obs.slot_uid.shape[0]))
            return {"gate": p["gate_logit"], "guard": p["guard"], "primitive": p["primitive_logits"],
                    "collision": p["collision_logit"], "mode": arms_model.mode_logits(params["model"], out, c.mask),
                    "slot": dl["slot"], "dest": dl["dest"]}
        return total, metrics, jax.vmap(logits)(batch)

    # A batch with a spoken recall whose target is open, and a padding sample.
    batch = next(b for b in batches if ((b["labels"]["recall_target"] >= 0) & b["instr_q_active"].any(1))[:-1].any())
    batch = {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in batch.items()}
    batch["valid"][-1] = False
    return dict(cfg=cfg, data=data, tables=tables, batches=batches, batch=batch, stats=stats, params=params,
                run=run, weights=weights, stream_ids=ids, policy=pol)


# ----------------------------------------------------------------------------- the context property

def _reference_context(setup, sid: str, t: int, rgb: np.ndarray):
    """The policy's own context at tick t of stream `sid`: its `perceive` run tick by tick from an
    empty memory (completions written as they happen), the observation built from the stream
    program as arms_jax.observation.observe builds it, then `Policy.context`."""
    pol, params = setup["policy"], setup["params"]
    rec = mcap_io.read_stream(ds.shard_path(setup["data"], sid))
    prog = streams.StreamProgram(**{k: np.asarray(rec.meta["program"][k]) for k in streams.StreamProgram._fields})
    ids, mask = observation.instruction_table(prog, setup["cfg"].data.instr_len)
    q_all = observation.parse_queries(prog)
    lab = rec.labels
    done = {tk: [] for tk in range(rec.ticks)}
    for e in rec.events:
        done[e["tick"]].append(e)
    perceive = jax.jit(pol.perceive)
    ps = pol.init_state(jax.random.PRNGKey(0), np.zeros(14))
    for tau in range(t + 1):
        spoken = prog.in_valid & (prog.in_tick <= tau)
        m = mask & spoken[:, None]
        dv, du, dc, dd = np.zeros(2, bool), np.full(2, -1), np.full(2, -1), np.full(2, -1)
        for e in done[tau]:
            a = e["arm"]
            dv[a], du[a] = True, e["obj_id"]
            dc[a], dd[a] = objects.CLASS_NAMES.index(e["obj_class"]), oracle.VERB_OF_DEST.index(e["verb"])
        obs = observation.PolicyObs(
            rgb=jnp.asarray(rgb), seg=jnp.asarray(rec.seg[tau], jnp.int32), proprio=jnp.asarray(rec.proprio[tau]),
            t=jnp.int32(tau), slot_uid=jnp.asarray(lab["slot_obj"][tau]),
            instr_ids=jnp.where(m, ids, tok.PAD), instr_mask=jnp.asarray(m), instr_spoken=jnp.asarray(spoken),
            instr_new=jnp.asarray(prog.in_valid & (prog.in_tick == tau)),
            instr_query=dataclasses.replace(q_all, active=q_all.active & jnp.asarray(spoken)),
            done_valid=jnp.asarray(dv), done_uid=jnp.asarray(du, jnp.int32), done_class=jnp.asarray(dc, jnp.int32),
            done_dest=jnp.asarray(dd, jnp.int32),
            teacher=observation.teacher(trigger=lab["trigger"][tau], primitive=lab["primitive"][tau],
                                        collision=lab["collision"][tau]))
        ps, p = perceive(params, ps, obs)
    return pol.context(params, ps, obs, p)


def test_training_context_is_the_policys_context(setup):
    """Bit-identical tokens, mask and segment ids (embeddings to float32 rounding) at samples with
    instructions, memory, an open recall and fired gates."""
    tables, params = setup["tables"], setup["params"]
    fwd = jax.jit(lambda s: B.policy_forward(tables, params, s, jax.random.PRNGKey(3),
                                             B.drop_vector(tables, jax.random.PRNGKey(0), 0.0))[:2])
    recall = lambda b, i: bool((b["labels"]["recall_target"][i] >= 0) & b["instr_q_active"][i].any())  # noqa
    picks = ([(b, i) for b in setup["batches"] for i in range(N) if recall(b, i)][:3]
             + [(b, i) for b in setup["batches"] for i in range(N) if not recall(b, i) and b["hist_valid"][i].any()][:3]
             + [(b, i) for b in setup["batches"][:2] for i in range(2)])
    seen = {"recall": 0, "memory": 0, "gate": 0}
    checked = 0
    for b, i in picks:
        s = jax.tree.map(lambda x: jnp.asarray(x[i]), b)
        c, obj_start = fwd(s)
        ref, ref_start = _reference_context(setup, setup["stream_ids"][b["stream"][i]], int(b["tick"][i]),
                                            b["rgb"][i, -1])
        assert obj_start == ref_start
        for f in ("tokens", "mask", "segment_ids", "use_embed"):
            np.testing.assert_array_equal(np.asarray(getattr(c, f)), np.asarray(getattr(ref, f)), err_msg=f)
        # vision / object embeddings: the same float32 functions compiled in different jits (XLA fuses
        # them differently); measured max difference ~5e-7
        np.testing.assert_allclose(np.asarray(c.embeds), np.asarray(ref.embeds), rtol=1e-5, atol=2e-6)
        seg, mask = np.asarray(c.segment_ids), np.asarray(c.mask)
        seen["memory"] += int(mask[seg == ctx.SEG_MEMORY].sum() > 0)
        seen["gate"] += int(mask[seg == ctx.SEG_GATE].any())
        seen["recall"] += int(recall(b, i))
        checked += 1
    assert checked == 10 and all(v > 0 for k, v in seen.items() ), seen


def test_instruction_tags_match_the_policys_encoding():
    """The in-jit retagging equals tokenizer.encode with the kind tag, incl. texts that fill the slot."""
    L = 12
    texts = ["stow it", "x" * 10, "y" * 9, "a much longer instruction than fits", ""]
    kinds = [0, 1, 2, 1, 0]
    tags = ["<instr>", "<guard>", "<recall>", "<guard>", "<instr>"]
    raw = np.stack([tok.encode(t, L)[0] for t in texts])
    s = {"instr_ids": jnp.asarray(raw[:3]), "instr_valid": jnp.array([True, True, False]),
         "instr_kind": jnp.asarray(kinds[:3])}
    for lo in (0, 2):
        s = {"instr_ids": jnp.asarray(raw[lo:lo + 3]), "instr_valid": jnp.array([True, True, True]),
             "instr_kind": jnp.asarray(kinds[lo:lo + 3])}
        ids, mask = B.instruction_tokens(s)
        for j in range(3):
            want, wmask = tok.encode(texts[lo + j], L, prefix=(tags[lo + j],))
            np.testing.assert_array_equal(np.asarray(ids[j]), want, err_msg=texts[lo + j])
            np.testing.assert_array_equal(np.asarray(mask[j]), wmask)
    s = {"instr_ids": jnp.asarray(raw[:3]), "instr_valid": jnp.array([True, False, True]),
         "instr_kind": jnp.asarray(kinds[:3])}
    ids, mask = B.instruction_tokens(s)
    assert not bool(mask[1].any()) and bool((ids[1] == tok.PAD).all())


# ----------------------------------------------------------------------------- the terms

def _np_xent(logits, label):
    z = logits.astype(np.float64)
    lse = np.log(np.exp(z - z.max(-1, keepdims=True)).sum(-1)) + z.max(-1)
    return lse - np.take_along_axis(z, np.clip(label, 0, z.shape[-1] - 1)[..., None], -1)[..., 0]


def _np_bce(x, y):
    x = x.astype(np.float64)
    return np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0) - x * y


def _mean(loss, w):
    assert w.sum() > 0
    return (loss * w).sum() / w.sum()


def test_each_term_matches_a_float64_reference(setup):
    b, lab = setup["batch"], setup["batch"]["labels"]
    total, m, lg = jax.device_get(setup["run"](setup["params"], b, setup["stats"]))
    v = b["valid"].astype(np.float64)
    # gate: BCE per spoken guard slot (the slot's own trigger label).
    guard = b["instr_valid"] & (b["instr_kind"] == 1)
    np.testing.assert_array_equal(lg["guard"], guard)
    np.testing.assert_allclose(m["gate"], _mean(_np_bce(lg["gate"], lab["trigger"]), guard * v[:, None]), rtol=1e-5)
    np.testing.assert_allclose(m["primitive"], _mean(_np_xent(lg["primitive"], lab["primitive"]),
                                                     np.broadcast_to(v[:, None], (N, 2))), rtol=1e-5)
    np.testing.assert_allclose(m["collision"], _mean(_np_bce(lg["collision"], lab["collision"]), v), rtol=1e-5)
    np.testing.assert_allclose(m["mode"], _mean(_np_xent(lg["mode"], lab["arm_mode"]),
                                                np.broadcast_to(v[:, None], (N, 2))), rtol=1e-5)
    # slot: the arm's labelled slot, or S ("none") for an arm without a target.
    S = lab["slot_obj"].shape[1]
    target = np.where(lab["arm_slot"] >= 0, lab["arm_slot"], S)
    assert (target == S).any() and (target < S).any()
    np.testing.assert_allclose(m["slot"], _mean(_np_xent(lg["slot"], target), v[:, None] * np.ones(2)), rtol=1e-5)
    # dest: only arms with a task.
    has = (lab["arm_dest"] >= 0) * v[:, None]
    np.testing.assert_allclose(m["dest"], _mean(_np_xent(lg["dest"], lab["arm_dest"]), has), rtol=1e-5)
    want = sum(setup["weights"][t] * float(m[t]) for t in loss_lib.TERMS)
    np.testing.assert_allclose(total, want, rtol=1e-6)
    assert m["flow"] > 0 and "retrieval" not in m


def test_begin_ticks_weigh_in_the_pointer_terms_and_are_reported_alone(setup):
    """train.pointer_begin_weight k: an arm's begin tick counts k times in the slot and dest terms
    (float64 reference over the same logits); slot_begin / dest_begin are those terms on the begin
    ticks alone, whatever k, and weigh nothing in the total."""
    b = {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in setup["batch"].items()}
    lab = b["labels"] = {k: v.copy() for k, v in b["labels"].items()}
    mode = lab["arm_mode"]
    has = (lab["arm_dest"] >= 0) & b["valid"][:, None]
    i, a = map(int, np.argwhere(has)[0])
    mode[i, a] = 1                                  # one begin tick with a slot and a destination label
    begin = (mode == 1) & b["valid"][:, None]
    assert begin.sum() >= 1 and (has & ~begin).any()
    _, _, lg = jax.device_get(setup["run"](setup["params"], b, setup["stats"]))
    tables, params, stats, weights = setup["tables"], setup["params"], setup["stats"], setup["weights"]
    run = jax.jit(lambda k: loss_lib.batch_loss(params, tables, weights, jax.random.PRNGKey(7), b, stats, 0.0,
                                                begin_weight=k))
    (_, m1), (t3, m3) = jax.device_get(run(1.0)), jax.device_get(run(3.0))
    v = b["valid"].astype(np.float64)[:, None] * np.ones(2)
    S = lab["slot_obj"].shape[1]
    target = np.where(lab["arm_slot"] >= 0, lab["arm_slot"], S)
    w3 = v * np.where(begin, 3.0, 1.0)
    np.testing.assert_allclose(m3["slot"], _mean(_np_xent(lg["slot"], target), w3), rtol=1e-5)
    np.testing.assert_allclose(m3["dest"], _mean(_np_xent(lg["dest"], lab["arm_dest"]), w3 * has), rtol=1e-5)
    np.testing.assert_allclose(m1["dest"], _mean(_np_xent(lg["dest"], lab["arm_dest"]), v * has), rtol=1e-5)
    for m in (m1, m3):
        np.testing.assert_allclose(m["dest_begin"], _mean(_np_xent(lg["dest"], lab["arm_dest"]), v * begin * has),
                                   rtol=1e-5)
        np.testing.assert_allclose(m["slot_begin"], _mean(_np_xent(lg["slot"], target), v * begin), rtol=1e-5)
    np.testing.assert_allclose(t3, sum(weights[t] * float(m3[t]) for t in loss_lib.TERMS), rtol=1e-6)
    assert not set(loss_lib.DIAGNOSTICS) & set(weights)


def test_slot_label_naming_an_empty_slot_is_skipped():
    lab = {"arm_slot": jnp.array([2, -1]), "arm_mode": jnp.array([1, 0])}
    t, w = B.slot_target(lab, jnp.array([5, 6, -1, 7]))
    np.testing.assert_array_equal(t, [2, 4])
    np.testing.assert_array_equal(w, [0.0, 1.0])
    t, w = B.slot_target(lab, jnp.array([5, 6, 8, 7]))
    np.testing.assert_array_equal(w, [1.0, 1.0])
    assert int(decision.slot_of_choice(t[1], 4)) == -1  # index S is the policy's "none"


def test_padding_samples_change_nothing(setup):
    b = setup["batch"]
    _, m0, _ = setup["run"](setup["params"], b, setup["stats"])
    junk = {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in b.items()}
    junk["action"][-1] = 1e3
    junk["proprio"][-1] = -50.0
    junk["rgb"][-1] = 255 - junk["rgb"][-1]
    for k in junk["labels"]:
        junk["labels"][k][-1] = junk["labels"][k][0]
    _, m1, _ = setup["run"](setup["params"], junk, setup["stats"])
    for t in m0:
        np.testing.assert_allclose(m1[t], m0[t], rtol=1e-6, err_msg=t)


def test_validation_pools_each_term_over_batches(setup):
    """Two batches pooled (the run loop's validation record) equal the terms of their concatenation,
    for every term without flow noise; a mean of the two batch means would not."""
    t, bs = setup["tables"], setup["batches"]
    f = jax.jit(lambda b: loss_lib.batch_terms(setup["params"], t, jax.random.PRNGKey(3), b, setup["stats"], 0.0))
    first = jax.device_get(f(bs[0]))
    # a second batch with fewer weighted entries (padding samples): there batch means and pooling differ
    b1, b2 = bs[0], {k: (dict(v) if isinstance(v, dict) else v.copy()) for k, v in bs[1].items()}
    b2["valid"][1:] = False
    both = jax.tree.map(lambda x, y: np.concatenate([x, y]), b1, b2)
    parts = [first, jax.device_get(f(b2))]
    summed = {k: tuple(np.float64(a) + np.float64(b) for a, b in zip(parts[0][k], parts[1][k])) for k in parts[0]}
    pooled, whole = loss_lib.pooled(summed, setup["weights"]), loss_lib.pooled(jax.device_get(f(both)),
                                                                                setup["weights"])
    for k in loss_lib.TERMS:
        if k != "flow":
            np.testing.assert_allclose(pooled[k], whole[k], rtol=1e-5, err_msg=k)
    means = [float(p["gate"][0] / max(p["gate"][1], 1.0)) for p in parts]
    assert abs(np.mean(means) - whole["gate"]) > 1e-6


def test_actions_are_quantile_normalised(setup):
    """Mapping raw actions and their statistics through the same affine map leaves the loss unchanged;
    changing only the stats changes the flow term."""
    b, st = setup["batch"], setup["stats"]
    scale, shift = 3.0, 0.7
    moved = dict(b, action=b["action"] * scale + shift)
    st2 = {k: s._replace(q01=s.q01 * scale + shift, q99=s.q99 * scale + shift) for k, s in st.items()}
    _, m0, _ = setup["run"](setup["params"], b, st)
    _, m1, _ = setup["run"](setup["params"], moved, st2)
    _, m2, _ = setup["run"](setup["params"], b, st2)
    for t in ("flow", "total"):
        np.testing.assert_allclose(m1[t], m0[t], rtol=2e-4, err_msg=t)
    assert abs(float(m2["flow"]) - float(m0["flow"])) > 1e-3
    y = B.normalize_sample({"action": st["action"].q01[None], "proprio": st["proprio"].q99[None] * 7}, st)
    np.testing.assert_allclose(y["action"], -1.0, atol=1e-5)
    np.testing.assert_allclose(y["proprio"], st["proprio"].q99[None] * 7)  # the policy reads raw proprio


def test_params_are_the_policys_and_the_quantiles_get_no_gradient(setup):
    params, tables = setup["params"], setup["tables"]
    assert set(params) == {"model", "decision", "action_q01", "action_q99"}
    np.testing.assert_array_equal(params["action_q01"], setup["stats"]["action"].q01)
    grads = jax.jit(jax.grad(lambda p: loss_lib.batch_loss(p, tables, setup["weights"], jax.random.PRNGKey(1),
                                                           setup["batch"], setup["stats"], 0.0)[0]))(params)
    for k in B.FROZEN:
        assert not np.asarray(grads[k]).any()
    for k in ("obj_embed", "recall_flag", "slot", "none", "dest"):   # every decision head learns
        assert any(np.abs(np.asarray(x)).sum() > 0 for x in jax.tree.leaves(grads["decision"][k])), k
    from train import optim, step
    mask = optim.trainable_mask(params, tuple(step.make_optimizer(setup["cfg"].train).cfg.frozen))
    assert mask["action_q01"] is False and mask["action_q99"] is False and mask["decision"]["none"]["w"] is True


# ----------------------------------------------------------------------------- dropout and ablations

def test_ablate_equals_building_without_the_segments():
    rng = np.random.default_rng(0)
    segs = [ctx.embed_segment(jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), jnp.array([True, True, False])),
            ctx.text_segment(jnp.array([5, 6, 0]), jnp.array([True, True, False]), ctx.SEG_INSTR),
            ctx.text_segment(jnp.array([7, 8]), jnp.array([True, True]), ctx.SEG_STATE),
            ctx.text_segment(jnp.array([9, 10, 11]), jnp.array([True, True, True]), ctx.SEG_MEMORY)]
    for kinds in [(ctx.SEG_STATE,), (ctx.SEG_MEMORY,), (ctx.SEG_STATE, ctx.SEG_MEMORY, ctx.SEG_IMAGE), ()]:
        drop = jnp.zeros((ctx.NUM_SEG,), bool).at[jnp.array(kinds, jnp.int32)].set(True)
        a, b = B.ablate(ctx.build(segs), drop), ctx.build(segs, ablate=kinds)
        for f in ("tokens", "embeds", "mask", "segment_ids", "use_embed"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=(kinds, f))


def test_context_dropout_draws_each_segment_independently(setup):
    tables = setup["tables"]
    key = jax.random.PRNGKey(0)
    assert not np.asarray(B.drop_vector(tables, key, 0.0)).any()
    full = np.asarray(B.drop_vector(tables, key, 1.0))
    assert full[list(B.DROPPABLE)].all() and full.sum() == len(B.DROPPABLE)
    drops = np.array([np.asarray(B.drop_vector(tables, k, 0.5))[list(B.DROPPABLE)]
                      for k in jax.random.split(key, 400)])
    np.testing.assert_allclose(drops.mean(0), 0.5, atol=0.08)
    assert abs(np.corrcoef(drops.T)[0, 1]) < 0.15
    # The policy's own ablations are fixed drops, whatever the dropout.
    pol = dataclasses.replace(setup["cfg"].policy, memory_mode="none", embodied_state=False)
    t2 = B.make_tables({"verb": {"stowed": 0}, "obj_class": {"banana": 0}}, pol, setup["cfg"].model, 8)
    d = np.asarray(B.drop_vector(t2, key, 0.0))
    assert d[ctx.SEG_STATE] and d[ctx.SEG_MEMORY] and d.sum() == 2
