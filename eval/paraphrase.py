"""Does the trigger gate read a guard's object from a paraphrase it never trained on?

The gate head (models.heads.gate_logits) is trained alone on guard texts of the *train*
templates and scored on the *held-out* ones (sim_mjx/data/instructions.json), with its visual
side made ideal: one learned token per object class stands for "this object is in view". For
each guard text and each of the 17 classes the label is whether the class satisfies the guard
(its class, or its category, as the oracle's `_matches`). What the head gets wrong on the
held-out texts is then its reading of the language, nothing else. The token embeddings are
learned with the head (in the policy they are the backbone's, shared).

    python -m eval.paraphrase [--gate-text mean,match,match_max] [--preset compact] [--steps 3000] [--lr 1e-3]
        [--schedule constant] [--background K] [--out DIR]

With `--background K`, K more learned tokens are in view beside every class (what the streams
always show), and each guard is also scored with only them in view, where it must be off: the
scene before the guard's object appears, where the closed-loop "match" gate lit early
(docs/RESULTS.md, "The match gate in closed loop").

writes `paraphrase.md` (one row per gate_text and split) and `paraphrase.jsonl`. Scores per
(guard, class) pair: accuracy, recall (matching classes the gate turns on for), false-positive
rate, BCE; and per guard: exact (every class right). Held-out rows are also split by
paraphrase, urgency phrase and guard type (by_class 1: a class, 0: a category).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

TEXT_LEN = 104        # policy.instr_len's default


def guard_texts(split: str, n: int, seed: int, instr_len: int = TEXT_LEN) -> dict[str, np.ndarray]:
    """n random guard instructions of `split` -> {"ids", "mask" [n, L], "label" bool[n, C],
    "paraphrase", "urgency", "by_class", "target" (the class or category named) [n]}: what (a class or a category), destination, urgency tier and
    paraphrase drawn uniformly; label[i, c]: class c satisfies guard i."""
    from arms_jax.observation import KIND_TAG, encode_instruction
    from sim_mjx import language, objects, streams

    rng = np.random.default_rng(seed)
    n_para = language.num_paraphrases(language.KINDS.index("guard"), split)
    num_classes = len(objects.CLASS_NAMES)
    ids, mask, what, by_class, para, urg, target = [], [], [], [], [], [], []
    for _ in range(n):
        bc = bool(rng.random() < 0.5)
        w = int(rng.integers(num_classes if bc else len(streams.CATEGORIES)))
        ins = language.Instr(kind=streams.GUARD, what=w, by_class=bc, dest=int(rng.integers(3)),
                             priority=int(rng.integers(language.PRIORITY_TIERS)),
                             paraphrase=int(rng.integers(n_para)))
        text = language.render(ins, split, objects.CLASS_NAMES, streams.CATEGORIES)
        i, m = encode_instruction(text, KIND_TAG[streams.GUARD], instr_len)
        ids.append(i), mask.append(m), what.append(w), by_class.append(bc)
        target.append(objects.CLASS_NAMES[w] if bc else f"category {streams.CATEGORIES[w]}")
        para.append(ins.paraphrase), urg.append(ins.priority)
    what, by_class = np.array(what), np.array(by_class)
    cls = np.arange(num_classes)
    label = np.where(by_class[:, None], what[:, None] == cls[None],
                     streams.CLASS_CATEGORY[None, :] == what[:, None])
    return {"ids": np.stack(ids), "mask": np.stack(mask), "label": label,
            "paraphrase": np.array(para), "urgency": np.array(urg), "by_class": by_class, "target": np.array(target)}


def scores(logits: np.ndarray, label: np.ndarray, names: Sequence[str] | None = None) -> dict:
    """[n, C] gate logits vs bool labels -> accuracy / recall / fpr / exact (percent), bce, and
    "wrongly_lit": the class lit most often where it does not match ({"class" (its name in `names`,
    default its index), "percent"} of the n guards; None if none is)."""
    pred, lab = np.asarray(logits) > 0, np.asarray(label, bool)
    x = np.asarray(logits, np.float64)
    bce = np.maximum(x, 0) - x * lab + np.log1p(np.exp(-np.abs(x)))
    wrong = (pred & ~lab).sum(0)
    c = int(np.argmax(wrong)) if wrong.size else 0
    names = tuple(names) if names is not None else tuple(map(str, range(lab.shape[1])))
    return {"accuracy": 100 * float((pred == lab).mean()),
            "recall": 100 * float(pred[lab].mean()) if lab.any() else None,
            "fpr": 100 * float(pred[~lab].mean()) if (~lab).any() else None,
            "exact": 100 * float((pred == lab).all(1).mean()), "bce": float(bce.mean()), "n": int(len(lab)),
            "wrongly_lit": {"class": names[c], "percent": 100 * float(wrong[c]) / len(lab)} if wrong.any() else None}


def train_gate(model_cfg, steps: int, batch: int, lr: float, seed: int, train_set: dict, progress: bool = True,
               schedule: str = "constant", background: int = 0):
    """Train the gate head + token embeddings + per-class visual tokens on `train_set` with the
    project's AdamW (warmup, then `schedule`: "constant", "warmup_cosine" or "linear"); returns
    (params, logits_fn(params, ids, mask) -> [n, C], or [n, C + 1] with `background`).

    background K > 0: K more learned tokens are in view with every class (what the streams always
    show: receptacles, table, arms), and a last column scores the guard with those alone in view (the
    scene before its object appears; label off)."""
    import jax
    import jax.numpy as jnp

    from arms_jax.plumbing.progress import bar
    from models import heads
    from train.config import TrainConfig
    from train.optim import make_optimizer

    num_classes = train_set["label"].shape[1]
    k = jax.random.split(jax.random.key(seed), 3)
    params = {"embed": jax.random.normal(k[0], (model_cfg.vocab_size, model_cfg.width)) * 0.02,
              "classes": jax.random.normal(k[1], (num_classes, model_cfg.width)) * 0.02,
              "gate": heads.gate_init(k[2], model_cfg)}
    if background:
        params["background"] = jax.random.normal(jax.random.fold_in(k[1], 1), (background, model_cfg.width)) * 0.02
    seen = jnp.ones((1 + background,), bool)

    def logits(p, ids, mask):
        def per_guard(i, m):
            emb = p["embed"][i][None]

            def gate(c, c_mask):   # the class token c (masked out: nothing but the background) in view
                vis = jnp.concatenate([c[None], p["background"]]) if background else c[None]
                return heads.gate_logits(p["gate"], model_cfg, vis, seen.at[0].set(c_mask), emb, m[None], i[None])[0]
            out = jax.vmap(lambda c: gate(c, True))(p["classes"])
            return jnp.concatenate([out, gate(p["classes"][0], False)[None]]) if background else out
        return jax.vmap(per_guard)(ids, mask)

    def loss(p, ids, mask, lab):
        if background:                                 # with only the background in view, every guard is off
            lab = jnp.concatenate([lab, jnp.zeros(lab.shape[:1] + (1,), lab.dtype)], axis=1)
        return heads.sigmoid_xent(logits(p, ids, mask), lab).mean()

    tcfg = TrainConfig(steps=steps, batch_size=batch, lr=lr, warmup_steps=min(100, steps // 10),
                       schedule=schedule, weight_decay=0.0, ema_decay=0.0)
    opt = make_optimizer(tcfg)

    @jax.jit
    def step(p, s, ids, mask, lab):
        value, g = jax.value_and_grad(loss)(p, ids, mask, lab)
        p, s, _ = opt.update(g, s, p)
        return p, s, value

    state = opt.init(params)
    rng = np.random.default_rng(seed)
    n = train_set["ids"].shape[0]
    data = {k_: jnp.asarray(train_set[k_]) for k_ in ("ids", "mask", "label")}
    with bar(total=steps, desc=f"gate_text={model_cfg.gate_text}", unit="step", disable=None if progress else True) as pb:
        for _ in range(steps):
            j = jnp.asarray(rng.integers(0, n, batch))
            params, state, value = step(params, state, data["ids"][j], data["mask"][j],
                                        data["label"][j].astype(jnp.float32))
            pb.update(1)
    return params, jax.jit(logits)


def run(gate_texts: Sequence[str], preset: str = "compact", steps: int = 3000, batch: int = 64, lr: float = 1e-3,
        seed: int = 0, n_train: int = 4096, n_eval: int = 1024, progress: bool = True,
        schedule: str = "constant", background: int = 0) -> list[dict]:
    """One row per (gate_text, split[, group]): `scores` plus identifying fields; with `background`,
    "empty_on": the percent of guards lit with only the background in view (None without)."""
    from models.config import PRESETS
    from sim_mjx import objects

    train_set = guard_texts("train", n_train, seed)
    evals = {"train": guard_texts("train", n_eval, seed + 1), "heldout": guard_texts("heldout", n_eval, seed + 2)}
    rows = []
    for gt in gate_texts:
        cfg = dataclasses.replace(PRESETS[preset], gate_text=gt, dtype="float32")
        params, logits = train_gate(cfg, steps, batch, lr, seed, train_set, progress, schedule, background)
        base = {"gate_text": gt, "preset": preset, "steps": steps, "batch": batch, "lr": lr, "schedule": schedule,
                "seed": seed, "background": background}
        C = len(objects.CLASS_NAMES)

        def scored(lg, lab):
            empty = 100 * float((lg[:, C] > 0).mean()) if background else None
            return {**scores(lg[:, :C], lab, objects.CLASS_NAMES), "empty_on": empty}
        for split, d in evals.items():
            lg = np.asarray(logits(params, d["ids"], d["mask"]))
            rows.append({**base, "split": split, "group": "all", **scored(lg, d["label"])})
            if split == "heldout":
                for col in ("paraphrase", "urgency", "by_class", "target"):
                    for v in np.unique(d[col]):
                        sel = d[col] == v
                        name = f"{col} {int(v)}" if col != "target" else f"target {v}"
                        rows.append({**base, "split": split, "group": name, **scored(lg[sel], d["label"][sel])})
    return rows


def target_table(rows: Sequence[dict]) -> str:
    """Held-out recall / exact per named class or category, one column pair per gate_text."""
    from eval.report import fmt
    rows = [r for r in rows if r["group"].startswith("target ")]
    texts = list(dict.fromkeys(r["gate_text"] for r in rows))
    by = {(r["group"][7:], r["gate_text"]): r for r in rows}
    lines = ["| guard names | guards | " + " | ".join(f"{t}: recall | {t}: exact | {t}: most often lit wrongly"
                                                   for t in texts) + " |",
             "|---|---:|" + "---:|---:|---|" * len(texts)]

    def lit(r):
        w = r.get("wrongly_lit")
        return f"{w['class']} ({fmt(w['percent'])} %)" if w else "–"
    for name in sorted({g for g, _ in by}, key=lambda g: (g.startswith("category"), g)):
        cells = [f"{fmt(by[name, t]['recall'])} | {fmt(by[name, t]['exact'])} | {lit(by[name, t])}" for t in texts]
        lines.append(f"| {name} | {by[name, texts[0]]['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table(rows: Sequence[dict]) -> str:
    from eval.report import fmt
    lines = ["| gate_text | background | split | group | guards | accuracy | recall | false positives | exact | BCE "
             "| on with only the background |",
             "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in (r for r in rows if not r["group"].startswith("target ")):
        lines.append(f"| {r['gate_text']} | {r.get('background', 0)} | {r['split']} | {r['group']} | {r['n']} | "
                     f"{fmt(r['accuracy'])} | {fmt(r['recall'])} | {fmt(r['fpr'])} | {fmt(r['exact'])} | "
                     f"{r['bce']:.3f} | {fmt(r.get('empty_on'))} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from arms_jax.plumbing.errors import ConfigError
    from arms_jax.plumbing.metrics_log import JsonlWriter
    from arms_jax.plumbing.rundir import atomic_write_text
    from arms_jax.plumbing.sections import check_section
    from models.config import PRESETS

    p = argparse.ArgumentParser(prog="python -m eval.paraphrase", description=__doc__.split("\n\n")[0])
    p.add_argument("--gate-text", default="mean,match", help="comma list of model.gate_text values")
    p.add_argument("--preset", default="compact", help="model preset whose widths the head takes")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--schedule", default="constant", choices=("constant", "warmup_cosine", "linear"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--background", type=int, default=0, metavar="K",
                   help="K learned tokens always in view beside each class, and a score with only them in view "
                        "(the scene before a guard's object appears; every guard off)")
    p.add_argument("--out", default="bench_results/paraphrase")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    texts = [t.strip() for t in a.gate_text.split(",") if t.strip()]
    try:
        if a.preset not in PRESETS:
            raise ConfigError(f"--preset: expected one of {', '.join(PRESETS)}, got {a.preset!r}")
        for t in texts:
            check_section(dataclasses.replace(PRESETS[a.preset], gate_text=t), "--gate-text (model)")
        if not texts or a.steps < 1 or a.batch < 1 or a.background < 0:
            raise ConfigError(f"--gate-text / --steps / --batch / --background: expected a value, ints >= 1 and "
                              f"an int >= 0, got {a.gate_text!r} / {a.steps} / {a.batch} / {a.background}")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = run(texts, a.preset, a.steps, a.batch, a.lr, a.seed, progress=not a.no_progress, schedule=a.schedule,
               background=a.background)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    md = table(rows) + "\nHeld-out guards by the class or category they name:\n\n" + target_table(rows)
    atomic_write_text(out / "paraphrase.md", "# The gate on held-out paraphrases (eval.paraphrase)\n\n" + md)
    with JsonlWriter(out / "paraphrase.jsonl", mode="w") as w:
        for r in rows:
            w.write(r)
    print(md)
    print(f"wrote {out / 'paraphrase.md'} and {out / 'paraphrase.jsonl'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
