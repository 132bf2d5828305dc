"""Train-step throughput: steps/s, samples/s and MFU of the jitted, sharded train step per preset.

The step is the one `arms train` runs (train/step.py: loss, grads, AdamW, NaN
guard, donated state) on one device batch in the loader's format (synthetic
values, so no dataset and no loader in the timing; `python -m eval.bench data`
measures the loader). Timing is wall-clock over `--steps` steps after a warm-up
step, blocking on the last step's outputs (async dispatch would otherwise hide
device work). Model FLOPs per step are analytic (eval.bench.model.flow_train_flops:
3 x the forward of the vision tower and the joint prefix/suffix pass, at the
prefix length the policy's context actually has; the small heads are left
out). XLA's cost analysis is not used for MFU because it counts the body of
the scanned layer stack once, not once per layer; it is reported beside as
`xla_TFLOP_per_step`. MFU = model FLOPs/s / peak, with the peak bf16 dense
FLOP/s of the card (`--peak-tflops` to override; none on CPU).

`--models 1,4` times each preset once per number of models trained at once
(`arms train --rows`: one vmapped step over a model axis, the paper's rows'
switches in turn): `model_steps_per_s` counts every model's step, and
`speedup` (against the first count listed) says what training them together
gains over one at a time.

`--attention xla,cudnn` times each preset once per attention implementation
(model.attention_impl) in one table; `speedup` is the first listed
implementation's step time over the row's, `attention_used` what the traced
step really ran.
"""
from __future__ import annotations

import argparse
import time

HELP = "train steps/s, samples/s and MFU of the sharded train step per preset (synthetic batch)"

# Dense bf16 peak FLOP/s by device kind (substring match), from the vendors' data sheets.
PEAK_TFLOPS = {"H100": 989.4, "H200": 989.4, "A100": 312.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--presets", default="tiny",
                   help="comma list of presets (tiny, compact, small, base, pi05), each optionally NAME:BATCH")
    p.add_argument("--batch-size", type=int, default=None, help="samples per step (default: the train preset's)")
    p.add_argument("--steps", type=int, default=10, help="timed steps")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (the best is reported)")
    p.add_argument("--fsdp", type=int, default=1, help="size of the mesh's fsdp axis")
    p.add_argument("--remat", action="store_true", help="rematerialise layers (model.remat) to save memory")
    p.add_argument("--remat-policy", default="nothing", help="what remat keeps (model.remat_policy): "
                   "nothing, dots, dots_no_batch")
    p.add_argument("--attention", default="auto", help="comma-separated model.attention_impl values, one "
                   "row each: auto, xla (einsum reference), cudnn (fused kernel, GPU + bf16)")
    p.add_argument("--models", default="1", help="comma-separated numbers of models trained at once (one row "
                   "each; the paper's rows' switches in turn, as arms train --rows)")
    p.add_argument("--peak-tflops", type=float, default=None, help="peak FLOP/s of the device (TFLOP/s)")
    p.add_argument("--out", default="bench_out", help="where train.md / train.jsonl go")


NUM_SLOTS = 8  # the stream families' object slots (sim_mjx.streams.Composer.check)


def synthetic_batch(cfg, batch_size: int, seed: int = 0) -> tuple[dict, dict]:
    """(batch, vocab): numpy arrays shaped like train.data.Loader's for `cfg` (a RunConfig)."""
    import numpy as np
    from models import tokenizer as tok
    rng = np.random.default_rng(seed)
    d, m = cfg.data, cfg.model
    Bn, F, I, L, K, H, G = (batch_size, d.frames, d.max_instructions, d.instr_len, d.history,
                            max(d.horizon, m.action_horizon), 3)
    S = m.image_size
    ids, mask = tok.encode_batch(["whenever a fruit appears, stow it in the bin"] * (Bn * I), L)
    batch = {
        "rgb": rng.integers(0, 256, (Bn, F, S, S, 3), dtype=np.uint8), "frame_mask": np.ones((Bn, F), bool),
        "proprio": rng.normal(0, 0.5, (Bn, 14)).astype(np.float32),
        "instr_ids": ids.reshape(Bn, I, L), "instr_mask": mask.reshape(Bn, I, L),
        "instr_valid": np.ones((Bn, I), bool), "instr_kind": np.tile(np.arange(I) % 3, (Bn, 1)).astype(np.int32),
        "instr_guard": np.tile(np.arange(I) % G, (Bn, 1)).astype(np.int32), "instr_age": np.zeros((Bn, I), np.int32),
        "action": rng.normal(0, 0.5, (Bn, H, 14)).astype(np.float32), "action_mask": np.ones((Bn, H), bool),
        "labels": {"trigger": rng.random((Bn, G)) < 0.2,
                   "primitive": rng.integers(0, 8, (Bn, 2)).astype(np.int32),
                   "collision": rng.random(Bn) < 0.1,
                   "recall_target": np.full((Bn,), 10, np.int32),
                   "arm_mode": rng.integers(0, 3, (Bn, 2)).astype(np.int32),
                   "arm_slot": rng.integers(-1, NUM_SLOTS, (Bn, 2)).astype(np.int32),
                   "arm_dest": rng.integers(-1, 3, (Bn, 2)).astype(np.int32),
                   "slot_obj": np.tile(10 + np.arange(NUM_SLOTS, dtype=np.int32), (Bn, 1))},
        # slot s is a vertical band of the image, so every object token pools some patches
        "seg": np.broadcast_to((np.arange(S) * NUM_SLOTS // S).astype(np.int16), (Bn, F, S, S)).copy(),
        **{k: np.full((Bn, I), -1, np.int32) for k in ("instr_q_verb", "instr_q_class", "instr_q_arm", "instr_q_k")},
        "instr_q_from_last": np.zeros((Bn, I), bool), "instr_q_active": np.zeros((Bn, I), bool),
        "tick": np.full((Bn,), 500, np.int32), "stream": np.zeros((Bn,), np.int32), "valid": np.ones((Bn,), bool),
        "hist_verb": rng.integers(0, 3, (Bn, K)).astype(np.int32),
        "hist_arm": rng.integers(0, 2, (Bn, K)).astype(np.int32),
        "hist_obj_id": (10 + np.arange(K, dtype=np.int32))[None].repeat(Bn, 0),
        "hist_obj_class": rng.integers(0, 3, (Bn, K)).astype(np.int32),
        "hist_tick": np.sort(rng.integers(0, 500, (Bn, K)), 1).astype(np.int32),
        "hist_valid": np.ones((Bn, K), bool)}
    vocab = {"verb": {"pick": 0, "place": 1, "stow": 2}, "obj_class": {"banana": 0, "carrot": 1, "cup": 2}}
    return batch, vocab


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def _prefix_tokens(tables, params, batch: dict) -> int:
    """Length of the backbone prefix (images + instructions + context segments) of one sample."""
    import jax
    import numpy as np

    from train import batch as B
    one = jax.tree.map(lambda a: np.asarray(a)[0], batch)
    drop = B.drop_vector(tables, jax.random.PRNGKey(0), 0.0)
    c = jax.eval_shape(lambda p, s: B.policy_forward(tables, p, s, jax.random.PRNGKey(0), drop)[0], params, one)
    return int(c.mask.shape[-1])


def bench_preset(name: str, args, batch_size=None, attention: str = "auto", models: int = 1) -> dict:
    import jax
    import numpy as np

    from arms_jax import config
    from arms_jax.plumbing import mesh as mesh_lib
    from eval.bench.model import check_attention_here, flow_train_flops
    from models import layers as L
    from models.counts import count_params
    from train import batch as B
    from train import normalize
    from train import step as step_lib

    cfg = config.preset(name)
    bs = batch_size or args.batch_size or cfg.train.batch_size
    cfg = config.override(cfg, {"train.batch_size": bs, "train.grad_accum": 1, "train.fsdp": args.fsdp,
                                "model.remat": bool(args.remat), "model.remat_policy": args.remat_policy,
                                "model.attention_impl": attention})
    check_attention_here(cfg.model)
    batch, vocab = synthetic_batch(cfg, bs)
    switches, policy_cfg = None, cfg.policy
    if models > 1:   # as arms train --rows: the paper's rows' switches in turn
        from eval import row_runs
        pcs = [pc for pc, _ in row_runs.plan(row_runs.ROW_SETS["paper"], cfg.policy).values()]
        switches, policy_cfg = step_lib.model_axis([pcs[i % len(pcs)] for i in range(models)])
    tables = B.make_tables(vocab, policy_cfg, cfg.model, NUM_SLOTS)
    mesh = mesh_lib.make_mesh(args.fsdp)
    opt = step_lib.make_optimizer(cfg.train)
    stats = {k: normalize.NormStats(*(np.full(14, v, np.float32) for v in (0.0, 1.0, -1.0, 1.0)))
             for k in B.NORM_KEYS}
    one = lambda: step_lib.init_state(B.init_params(tables, jax.random.PRNGKey(0), stats["action"]), opt)  # noqa: E731
    fresh = (lambda: step_lib.stack_states([one()] * models)) if models > 1 else one  # noqa: E731
    shape = jax.eval_shape(fresh)
    steps = step_lib.make_steps(cfg.model, cfg.train, tables, mesh, shape, switches=switches)
    state = jax.jit(fresh, out_shardings=step_lib.state_shardings(shape, mesh))()
    norm, dev_batch = step_lib.put_norm(stats, mesh), step_lib.put_batch(batch, mesh)

    L.attention_choices(reset=True)  # count only this step's attention calls
    t0 = time.perf_counter()
    compiled = steps.train.lower(state, dev_batch, norm).compile()
    compile_s = time.perf_counter() - t0
    used = "+".join(sorted(L.attention_choices(reset=True))) or "-"
    xla_flops = _flops(compiled)
    prefix_tokens = _prefix_tokens(tables, step_lib.unstack_state(state.params, 0) if models > 1 else state.params,
                                   batch)
    flops = models * bs * flow_train_flops(cfg.model, prefix_tokens)
    state, m = steps.train(state, dev_batch, norm)  # warm-up
    jax.block_until_ready(m)
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for _ in range(args.steps):
            state, m = steps.train(state, dev_batch, norm)
        jax.block_until_ready((state.params, m))
        best = min(best, (time.perf_counter() - t0) / args.steps)
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    peak = args.peak_tflops or next((v for k, v in PEAK_TFLOPS.items() if k in kind), None)
    peak_total = peak * 1e12 * jax.device_count() if peak and dev.platform != "cpu" else None
    achieved = flops / best
    return {"preset": name, "params_M": count_params(cfg.model)["total"] / 1e6, "batch": bs,
            "dtype": cfg.model.dtype, "attention": attention, "attention_used": used,
            "remat": cfg.model.remat_policy if cfg.model.remat else "off",
            "devices": f"{jax.device_count()}x {kind}", "compile_s": compile_s, "models": models,
            "steps_per_s": 1.0 / best, "model_steps_per_s": models / best, "samples_per_s": bs / best,
            "step_ms": best * 1e3, "model_step_ms": best * 1e3 / models,
            "prefix_tokens": prefix_tokens, "TFLOP_per_step": flops / 1e12, "TFLOP_per_s": achieved / 1e12,
            "xla_TFLOP_per_step": xla_flops / 1e12,
            "MFU": (achieved / peak_total) if peak_total else "n/a",
            "loss_finite": bool(np.all(np.isfinite(np.asarray(m["total"]))))}


def run(args: argparse.Namespace) -> int:
    from arms_jax import config
    from arms_jax.plumbing import compile_cache

    from eval.bench.common import add_speedups, int_list, write_results
    from eval.bench.model import attention_list, check_attention_here, check_remat_policy
    attns = attention_list(args.attention)
    check_remat_policy(args.remat_policy)
    items = [p.strip() for p in args.presets.split(",") if p.strip()]
    # Every (preset, attention) is checked before the first (long) compile, so a bad flag fails at once.
    for item in items:
        for a in attns:
            check_attention_here(config.override(config.preset(item.partition(":")[0]),
                                                 {"model.attention_impl": a}).model)
    compile_cache.enable()
    counts = int_list(args.models, "--models")
    rows = []
    for item in items:
        name, _, bs = item.partition(":")
        for a in attns:
            for n in counts:
                rows.append(bench_preset(name, args, int(bs) if bs else None, a, n))
                print(rows[-1], flush=True)
    add_speedups(rows, "model_step_ms", ("preset", "batch"))
    write_results(args.out, "train", rows,
                  header=f"python -m eval.bench train --presets {args.presets} --steps {args.steps} "
                         f"--attention {args.attention} --models {args.models}\n")
    return 0
