"""Loss terms and gate statistics of a training run's checkpoints on a whole split of its dataset.

    python docs/results/split_losses.py RUN DATA SPLIT STEP [STEP ...] [--every N] [--fed]

Reads every N-th batch (16 consecutive ticks) of SPLIT in stream order, un-augmented, with the
run's config and normalisation; prints one JSON line per checkpoint STEP. Each loss term is pooled
over the entries that carry its label (sum / weight over the pass, as the run loop's validation
record does since it pools too; records of older runs averaged batch means); the gate adds its accuracy at p = 0.5 on positive and negative
guard-ticks (tpr, tnr), the ROC AUC of its logits and the BCE of each stream. --fed also groups the
train streams' gate BCE by when the run's loader fed them: in the checkpoint segment that ends at
STEP, only in earlier segments, or never (train.loop.segment_loader: each segment of
train.checkpoint_every steps opens a freshly seeded loader over its slice of the streams).
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import checkpoint
from arms_jax import config as config_lib
from train import batch as B
from train import loss as loss_lib
from train import normalize
from train.data import Loader
from train.loop import segment_loader


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
    """Mann-Whitney AUC (ties count half); nan when a class is absent."""
    pos = label.astype(bool)
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if not n1 or not n0:
        return float("nan")
    _, inv, counts = np.unique(score, return_inverse=True, return_counts=True)
    start = np.cumsum(counts) - counts                 # rank of each distinct value: mean of its span
    ranks = (start + (counts + 1) / 2)[inv]
    return float((ranks[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def fed_streams(data: str, cfg, segments: int) -> list[Counter]:
    """Samples per train stream that each checkpoint segment of the run fed (what train.loop reads)."""
    out, per_seg = [], cfg.train.checkpoint_every * cfg.train.grad_accum
    mb = cfg.train.batch_size // cfg.train.grad_accum
    for seg in range(segments):
        c: Counter = Counter()
        with segment_loader(data, cfg, mb, per_seg, seg) as ld:
            for _ in range(per_seg):
                c.update(ld.stream_ids[i] for i in next(ld)["stream"].tolist())
        out.append(c)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("split")
    ap.add_argument("steps", type=int, nargs="+")
    ap.add_argument("--every", type=int, default=1, help="keep every N-th batch")
    ap.add_argument("--fed", action="store_true", help="group train streams by the segment that fed them")
    a = ap.parse_args()
    run = Path(a.run)
    cfg = config_lib.load(run / "config.json")
    norm = {k: jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), v)
            for k, v in normalize.stats_from_json(json.loads((run / "norm_stats.json").read_text())).items()}
    bs = 16
    with Loader(a.data, cfg.data, batch_size=bs, split=a.split, epochs=1, shuffle=False) as loader:
        batches = [b for i, b in enumerate(loader) if i % a.every == 0]
        ids = loader.stream_ids
        tables = B.make_tables(loader.vocab, cfg.policy, cfg.model, B.num_slots_of(loader.spec()))
    key = jax.random.PRNGKey(cfg.train.seed + 1)       # the run loop's validation key

    def one(params, k, s):
        s = B.normalize_sample(s, norm)
        terms = loss_lib.sample_terms(params, tables, k, s, 0.0)
        _, _, k_state = jax.random.split(k, 3)         # sample_terms' key for the policy's inputs
        _, _, p, _ = B.policy_forward(tables, params, s, k_state, B.drop_vector(tables, k, 0.0))
        return terms, p["gate_logit"], p["guard"] & s["valid"]

    fn = jax.jit(lambda params, b: jax.vmap(lambda k, s: one(params, k, s))(jax.random.split(key, bs), b))
    fresh = tables.policy.init_params(jax.random.PRNGKey(0))
    for step in a.steps:
        params = {**fresh, **checkpoint.restore(run / "checkpoints", step).trees["state"]["params"]}
        sums = {t: np.zeros(2) for t in loss_lib.TERMS}
        logits, labels, streams = [], [], []
        for b in batches:
            terms, gl, guard = jax.device_get(fn(params, b))
            for t in loss_lib.TERMS:
                sums[t] += [float(terms[t][0].sum()), float(terms[t][1].sum())]
            g = np.asarray(guard)
            logits.append(np.asarray(gl, np.float64)[g])
            labels.append(np.asarray(b["labels"]["trigger"]).astype(bool)[g])
            streams.append(np.broadcast_to(np.asarray(b["stream"])[:, None], g.shape)[g])
        lg, lb, st = np.concatenate(logits), np.concatenate(labels), np.concatenate(streams)
        bce = np.maximum(lg, 0) - lg * lb + np.log1p(np.exp(-np.abs(lg)))
        out = {"run": run.name, "split": a.split, "step": step, "samples": int(sum(b["valid"].sum() for b in batches))}
        out.update({t: float(v[0] / max(v[1], 1.0)) for t, v in sums.items()})
        out.update(guard_ticks=int(len(lb)), positives=int(lb.sum()), gate_bce=float(bce.mean()),
                   gate_tpr=float((lg[lb] > 0).mean()), gate_tnr=float((lg[~lb] <= 0).mean()),
                   gate_auc=roc_auc(lg, lb))
        per = {ids[i]: (float(bce[st == i].mean()), int((st == i).sum())) for i in np.unique(st)}
        out["gate_bce_by_stream"] = {k: round(v[0], 4) for k, v in per.items()}
        if a.fed and a.split == "train":
            segs = fed_streams(a.data, cfg, -(-step // cfg.train.checkpoint_every))
            last = set(segs[-1])
            earlier = set().union(*segs[:-1]) - last
            groups = {"last_segment": last, "earlier_only": earlier, "never": set(per) - last - earlier}
            for name, keys in groups.items():
                ks = [k for k in per if k in keys]
                n = sum(per[k][1] for k in ks)
                out[f"gate_bce_{name}"] = float(sum(per[k][0] * per[k][1] for k in ks) / max(n, 1))
                out[f"streams_{name}"] = len(ks)
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
