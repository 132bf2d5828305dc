"""Live training batches: oracle streams generated on the accelerator, cut into the Loader's windows (no disk).

    src = LiveSource(cfg, batch_size=8)
    stats = src.stats()                      # quantile statistics of the first pool (as dataset_stats)
    it = src.batches(start=0)                # micro-batch k = a pure function of (train.seed, k)
    batch = it.next()                        # the dict train.data.Loader yields, as device arrays

A *pool* is `data.live_streams` staged streams generated at once by the same
batched oracle rollout `arms data build` runs (`train.build.Builder`: env with
the head camera + `sim_mjx.oracle`, vmapped over streams and `lax.scan`ned over
ticks), kept on the default device as a `StreamPool`. Live stream i is the
stream `arms data build --seed train.seed` writes as shard i (same program,
same reset key), so a live run and an MCAP run see the same episodes.
Instruction text is rendered from the `train` paraphrases on the host once
per pool (a few strings per stream: the only host step; the tick arrays never
leave the device) and encoded with the Loader's text encoder.

Windows are cut from a pool inside one jitted, vmapped gather (`cut_batch`),
field for field as `train.data.Loader._assemble` does from a shard: frames
t - (F-1)*stride .. t (clamped at 0, masked), proprio at t, the action chunk
a[t : t+H] (last action repeated and masked past the end), every label of
`train.build.LABELS` at t, the instructions in their program slots (spoken at
or before t, with kind / guard id / age / parsed recall query), and the K
newest completions up to t (newest last). Differences from the MCAP path, by
construction: frames are the raw renders (the dataset stores JPEG), and
`vocab` (the ids of `hist_verb` / `hist_obj_class`) lists every verb and class
rather than those a dataset happens to contain; `train.batch.make_tables`
maps either to the policy's ids, so the model sees the same inputs.
Normalisation is the Loader path's: the run computes quantile statistics once
(here over every tick of pool 0's training streams) and the train step normalises actions.

Order: micro-batch k cuts from pool k // data.live_reuse, at (stream, tick)
pairs drawn with fold_in(key(train.seed), k) (uniformly, or `data.decision_fraction` of them
at decision ticks, as the Loader does); pool p holds streams
p*E .. p*E+E-1. So resuming at micro-batch k regenerates one pool and gives
the same batches bit for bit.

Validation (`data.live_val_fraction` f). f > 0: the last V = clamp(round(f*E),
1, E-1) streams of every pool are held out (training draws only from the
first E - V) and validation cuts its fixed-key batches from those V streams of
the pool the latest training micro-batch came from: no generation for it (a
separate validation pool costs as much as a training pool: 74 s of a 479 s
`compact` segment at E = 256, docs/BENCHMARKS.md). The price: the validation
set moves with the pool (deterministically: a resumed run validates as a
straight one).
f = 0: a separate pool of E streams numbered VAL_OFFSET + i, disjoint from
training, generated once per run.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.observation import parse_queries
from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.progress import bar
from sim_mjx import objects, oracle, streams
from train import build, mcap_io, normalize
from train.config import DataConfig
from train.data import KIND_IDS, QUERY_FIELDS, decision_ticks, text_encoder

VAL_OFFSET = 1 << 24         # validation stream numbers start here (disjoint from training streams)
# Every verb and class the oracle can produce, sorted as the Loader sorts a dataset's names.
VOCAB = {"verb": {v: i for i, v in enumerate(sorted(oracle.VERB_OF_DEST))},
         "obj_class": {c: i for i, c in enumerate(sorted(objects.CLASS_NAMES))}}


def vocab_ids(vocab) -> tuple[np.ndarray, np.ndarray]:
    """(oracle dest -> verb id, class index -> class id) in `vocab` (-1: a name the vocab lacks, as the
    Loader reads it). The dataset writer names an event VERB_OF_DEST[dest] / CLASS_NAMES[class]
    (Python indexing: -1 names the last); `cut` mirrors that with a modulo."""
    return (np.array([vocab["verb"].get(v, -1) for v in oracle.VERB_OF_DEST], np.int32),
            np.array([vocab["obj_class"].get(c, -1) for c in objects.CLASS_NAMES], np.int32))


# program instruction kind -> Loader kind id (train.build names FG foreground, GUARD guard, the rest recall)
_KIND_OF = np.array([KIND_IDS["foreground"], KIND_IDS["guard"]]
                    + [KIND_IDS["recall"]] * (len(streams.language.KINDS) - 2), np.int32)


class StreamPool(NamedTuple):
    """E generated streams of T ticks (leading axes [E, T]), on one device.

    rgb u8[E,T,H,W,3], seg i16[E,T,H,W], proprio / action f32[E,T,14], labels {name: [E,T,...]}
    (train.build.LABELS, dataset dtypes), ev_valid bool[E,T,2] and ev_uid / ev_class / ev_dest
    i32[E,T,2] (completed self-actions per arm, the memory's events), instr_ids i32[E,N,L] /
    instr_mask bool[E,N,L] (the Loader's encoding of each program slot's text), program
    (StreamProgram [E]), index i32[E] (stream numbers, the batch's `stream` field), filled i32[]
    (streams 0 .. filled-1 hold data; the rest is room, see train.dagger).
    """
    rgb: jax.Array
    seg: jax.Array
    proprio: jax.Array
    action: jax.Array
    labels: dict
    ev_valid: jax.Array
    ev_uid: jax.Array
    ev_class: jax.Array
    ev_dest: jax.Array
    instr_ids: jax.Array
    instr_mask: jax.Array
    program: Any
    index: jax.Array
    filled: jax.Array


def label_dtype(a) -> Any:
    """The dtype train.build.to_record stores a label as (bool, float32 or int32)."""
    dt = jnp.dtype(a.dtype)
    return jnp.bool_ if dt == jnp.bool_ else jnp.float32 if jnp.issubdtype(dt, jnp.floating) else jnp.int32


def encode_instructions(programs, instr_len: int, split: str = "train", path: Optional[str] = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Host: the Loader's (ids i32[E,N,L], mask bool[E,N,L]) of each program slot's rendered text
    ("<bos>text<eos>"; empty slots zero), as `arms data build` + train.data encode them."""
    p = jax.tree.map(np.asarray, programs)
    E = int(p.in_valid.shape[0])
    encode = text_encoder()
    ids = np.zeros((E, streams.MAX_INSTR, instr_len), np.int32)
    mask = np.zeros((E, streams.MAX_INSTR, instr_len), bool)
    for e in range(E):
        one = jax.tree.map(lambda x: x[e], p)
        for n, (_, text, _) in zip(np.flatnonzero(one.in_valid), streams.instructions(one, split, path=path)):
            ids[e, n], mask[e, n] = encode(text, instr_len)
    return ids, mask


def pool_from_records(rec: oracle.TickRecord, programs, instr_ids, instr_mask, index) -> StreamPool:
    """A StreamPool from oracle TickRecords [E, T] (device arrays stay on the device)."""
    labels = {n: jnp.asarray(getattr(rec, n)).astype(label_dtype(getattr(rec, n))) for n in build.LABELS}
    return StreamPool(
        rgb=jnp.asarray(rec.rgb, jnp.uint8), seg=jnp.asarray(rec.seg).astype(jnp.int16),
        proprio=jnp.asarray(rec.proprio, jnp.float32), action=jnp.asarray(rec.action, jnp.float32), labels=labels,
        ev_valid=jnp.asarray(rec.event_valid, bool), ev_uid=jnp.asarray(rec.event_uid, jnp.int32),
        ev_class=jnp.asarray(rec.event_class, jnp.int32), ev_dest=jnp.asarray(rec.event_dest, jnp.int32),
        instr_ids=jnp.asarray(instr_ids, jnp.int32), instr_mask=jnp.asarray(instr_mask, bool),
        program=jax.tree.map(jnp.asarray, programs), index=jnp.asarray(index, jnp.int32),
        filled=jnp.asarray(np.shape(index)[0], jnp.int32))


# ---------------------------------------------------------------- cutting windows

def _pad_to(x: jax.Array, n: int, fill) -> jax.Array:
    """[N, ...] -> [n, ...]: slots past N are empty (the Loader keeps program slots < n)."""
    x = x[:n]
    pad = n - x.shape[0]
    return x if pad <= 0 else jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])


def cut(pool: StreamPool, e: jax.Array, t: jax.Array, cfg: DataConfig, vocab=VOCAB) -> dict:
    """One Loader sample (no batch axis) of stream e at tick t: the fields of `train.data.Loader`
    (hist verb / class ids index `vocab`, a Loader's or the live VOCAB)."""
    verb_id, class_id = vocab_ids(vocab)
    T = pool.proprio.shape[1]
    F, H, I, K = cfg.frames, cfg.horizon, cfg.max_instructions, cfg.history
    ft = t + (jnp.arange(F) - (F - 1)) * cfg.frame_stride
    fi = jnp.maximum(ft, 0)
    at = t + jnp.arange(H)
    out = {"rgb": pool.rgb[e, fi], "frame_mask": ft >= 0, "seg": pool.seg[e, fi],
           "proprio": pool.proprio[e, t], "action": pool.action[e, jnp.minimum(at, T - 1)], "action_mask": at < T,
           "labels": {n: v[e, t] for n, v in pool.labels.items()},
           "tick": t.astype(jnp.int32), "stream": pool.index[e], "valid": jnp.ones((), bool)}

    # instructions: slot n is program instruction n, present once spoken
    prog = jax.tree.map(lambda x: x[e], pool.program)
    n = jnp.arange(streams.MAX_INSTR)
    spoken = prog.in_valid & (prog.in_tick <= t)
    kind = jnp.asarray(_KIND_OF)[prog.in_kind]
    q = parse_queries(prog)
    out["instr_ids"] = _pad_to(jnp.where(spoken[:, None], pool.instr_ids[e], 0), I, 0)
    out["instr_mask"] = _pad_to(pool.instr_mask[e] & spoken[:, None], I, False)
    out["instr_valid"] = _pad_to(spoken, I, False)
    out["instr_kind"] = _pad_to(jnp.where(spoken, kind, -1), I, -1)
    out["instr_guard"] = _pad_to(jnp.where(spoken & (prog.in_kind == streams.GUARD), n, -1), I, -1)
    out["instr_age"] = _pad_to(jnp.where(spoken, t - prog.in_tick, 0), I, 0)
    for name, (field, default) in QUERY_FIELDS.items():
        v = getattr(q, field)
        out[name] = _pad_to(jnp.where(spoken, v, default).astype(bool if isinstance(default, bool) else jnp.int32),
                            I, default)

    # memory: the K newest completions at or before t (tick-major, left arm first), newest last
    ticks = jnp.repeat(jnp.arange(T, dtype=jnp.int32), 2)
    arms = jnp.tile(jnp.arange(2, dtype=jnp.int32), T)
    sel = pool.ev_valid[e].reshape(-1) & (ticks <= t)
    count = jnp.cumsum(sel.astype(jnp.int32))
    pos = K - 1 - (count[-1] - count)
    idx = jnp.where(sel & (pos >= 0), pos, K)             # K: dropped
    fields = {"verb": jnp.asarray(verb_id)[pool.ev_dest[e].reshape(-1) % len(verb_id)], "arm": arms,
              "obj_id": pool.ev_uid[e].reshape(-1),
              "obj_class": jnp.asarray(class_id)[pool.ev_class[e].reshape(-1) % len(class_id)], "tick": ticks}
    for f, v in fields.items():
        out[f"hist_{f}"] = jnp.full((K,), -1, jnp.int32).at[idx].set(v, mode="drop")
    out["hist_valid"] = jnp.zeros((K,), bool).at[idx].set(True, mode="drop")
    return out


def cut_batch(pool: StreamPool, es: jax.Array, ts: jax.Array, cfg: DataConfig, vocab=VOCAB) -> dict:
    """Samples [B] at streams `es` [B], ticks `ts` [B] (vmapped `cut`)."""
    return jax.vmap(lambda e, t: cut(pool, e, t, cfg, vocab))(es, ts)


def draw(key: jax.Array, filled: jax.Array, ticks: int, n: int, decision: Optional[jax.Array] = None,
         fraction: float = 0.0, first: int = 0) -> tuple[jax.Array, jax.Array]:
    """n (stream, tick) pairs uniform over the ticks of streams first .. filled-1 (every stream has `ticks`).

    decision bool [E, T] (`train.data.decision_ticks` of the pool's arm_mode) with fraction f > 0:
    each pair is, with probability f, drawn uniformly among those streams' decision ticks
    instead (`data.decision_fraction`; uniform when they have none). first > 0 selects a pool's
    held-out validation streams (`data.live_val_fraction`); first = 0 draws as before, bit for bit.
    """
    ke, kt = jax.random.split(key)
    es, ts = (jax.random.randint(ke, (n,), first, jnp.maximum(filled, first + 1)),
              jax.random.randint(kt, (n,), 0, ticks))
    if decision is None or fraction <= 0:
        return es, ts
    kc, kd = jax.random.split(jax.random.fold_in(key, 1))
    e = jnp.arange(decision.shape[0])
    ok = decision & ((e >= first) & (e < filled))[:, None]
    flat = jax.random.choice(kd, ok.size, (n,), p=ok.reshape(-1) / jnp.maximum(ok.sum(), 1))
    take = jax.random.bernoulli(kc, fraction, (n,)) & ok.any()
    return jnp.where(take, flat // ticks, es), jnp.where(take, flat % ticks, ts)


def sample(pool: StreamPool, key: jax.Array, n: int, cfg: DataConfig, vocab=VOCAB, first: int = 0) -> dict:
    """A batch of n windows drawn by `draw` from the pool's streams first .. filled-1 (traceable):
    uniform, or with `cfg.decision_fraction` of them at decision ticks."""
    decision = decision_ticks(pool.labels["arm_mode"]) if cfg.decision_fraction > 0 else None
    es, ts = draw(key, pool.filled, pool.proprio.shape[1], n, decision, cfg.decision_fraction, first)
    return cut_batch(pool, es, ts, cfg, vocab)


# ---------------------------------------------------------------- the source

def fingerprint(cfg, kind: str = "live") -> str:
    """Identity of a generated data stream: the world, stream, data and oracle settings and the seed."""
    fields = ("horizon", "frames", "frame_stride", "max_instructions", "instr_len", "history", "live_streams")
    if cfg.data.live_val_fraction:   # listed only when set: fingerprints of runs without it stay as they were
        fields += ("live_val_fraction",)
    stream = dataclasses.asdict(cfg.stream)
    if tuple(stream["family_weights"]) == build.EVEN:   # as live_val_fraction: default runs keep their fingerprint
        del stream["family_weights"]
    d = {"kind": kind, "sim": dataclasses.asdict(cfg.sim), "stream": stream,
         "data": {k: getattr(cfg.data, k) for k in fields},
         "seed": cfg.train.seed, "oracle": repr(oracle.OracleConfig())}
    return f"{kind}-" + hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


class LiveSource:
    """Training batches generated live by the oracle (see the module docstring).

    The run loop (train/loop.py) reads: spec(), vocab, fingerprint, stats(capacity),
    batches(start) and val_batches(micro_batch).
    """

    kind = "live"

    def __init__(self, cfg, *, batch_size: int, progress: Optional[bool] = None):
        if batch_size < 1:
            raise ConfigError(f"train.batch_size: expected an int >= 1, got {batch_size}")
        self.cfg, self.batch_size, self.progress = cfg, int(batch_size), progress
        self.dcfg: DataConfig = cfg.data
        E, f = self.dcfg.live_streams, self.dcfg.live_val_fraction
        if f > 0 and E < 2:
            raise ConfigError(f"data.live_val_fraction: holding validation streams out of each pool ({f}) needs "
                              f"data.live_streams >= 2 (one to train on, one to validate), got {E}")
        # V held-out streams per pool (the last ones); 0: a separate validation pool
        self.val_streams = min(max(int(round(f * E)), 1), E - 1) if f > 0 else 0
        self.seed = int(cfg.train.seed)
        self.builder = build.Builder(cfg, batch=self.dcfg.live_streams)
        self.env, self.comp = self.builder.env, self.builder.comp
        self.ticks = int(self.comp.length)
        self.vocab = VOCAB
        self.fingerprint = fingerprint(cfg)
        self.instructions_path = cfg.stream.instructions
        self._pool: tuple[Optional[tuple[int, int]], Optional[StreamPool]] = (None, None)
        self._last = 0          # the pool of the latest training micro-batch (validation cuts from it)
        dc, V = self.dcfg, self.val_streams
        self._sample = jax.jit(lambda pool, key: sample(pool, key, self.batch_size, dc))
        # the held-out streams E-V .. E-1 of a training pool (whose `filled` hides them from training)
        self._val_sample = jax.jit(lambda pool, key: sample(
            pool._replace(filled=jnp.asarray(E, jnp.int32)), key, self.batch_size, dc, first=E - V))
        self._key = jax.random.key(self.seed)

    # -- pools

    def generate(self, ids: list[int]) -> StreamPool:
        """Oracle streams number `ids` (at most data.live_streams), as a StreamPool on the device."""
        with bar(total=len(ids) * self.ticks, desc="live pool", unit="tick",
                 disable=None if self.progress is None else not self.progress) as pb:
            progs, recs, _ = self.builder.rollout(list(ids), self.seed, on_chunk=pb.update, to_host=False)
        n = len(ids)
        take = lambda x: x[:n]  # noqa: E731  (the builder pads a short batch)
        progs, recs = jax.tree.map(take, progs), jax.tree.map(take, recs)
        ids_l, mask_l = encode_instructions(progs, self.dcfg.instr_len, "train", self.instructions_path)
        return pool_from_records(recs, progs, ids_l, mask_l, np.asarray(ids, np.int32))

    def pool(self, p: int, offset: int = 0) -> StreamPool:
        """Pool p (streams offset + p*E .. offset + p*E + E-1); the last one is kept. A training pool
        (offset 0) has filled = E - val_streams: its held-out validation streams are never drawn."""
        tag = (p, offset)
        if self._pool[0] != tag:
            E = self.dcfg.live_streams
            pool = self.generate([offset + p * E + i for i in range(E)])
            if offset == 0 and self.val_streams:
                pool = pool._replace(filled=jnp.asarray(E - self.val_streams, jnp.int32))
            self._pool = (tag, pool)
        return self._pool[1]

    # -- what the run loop reads

    def spec(self) -> dict:
        """name -> (shape, dtype) of every batch field, as Loader.spec (labels nested)."""
        shapes = jax.eval_shape(lambda: self._abstract_batch())
        return jax.tree.map(lambda s: (tuple(s.shape), np.dtype(s.dtype)), shapes)

    def _abstract_batch(self):
        E, T = 1, self.ticks
        env, S = self.env, self.env.scene.num_slots
        h, w = env.cfg.camera_height, env.cfg.camera_width
        z = lambda shape, dt: jnp.zeros(shape, dt)  # noqa: E731
        rec = oracle.TickRecord(
            action=z((E, T, 14), jnp.float32), proprio=z((E, T, 14), jnp.float32),
            trigger=z((E, T, streams.MAX_INSTR), bool), primitive=z((E, T, 2), jnp.int32), collision=z((E, T), bool),
            min_dist=z((E, T), jnp.float32), recall_target=z((E, T), jnp.int32), arm_mode=z((E, T, 2), jnp.int32),
            arm_slot=z((E, T, 2), jnp.int32), arm_dest=z((E, T, 2), jnp.int32), event_valid=z((E, T, 2), bool),
            event_uid=z((E, T, 2), jnp.int32), event_class=z((E, T, 2), jnp.int32), event_dest=z((E, T, 2), jnp.int32),
            slot_obj=z((E, T, S), jnp.int32), containment=z((E, T, S), jnp.int32), held_by=z((E, T, S), jnp.int32),
            arm_speed=z((E, T, 2), jnp.float32), paused=z((E, T, 2), bool), rgb=z((E, T, h, w, 3), jnp.uint8),
            seg=z((E, T, h, w), jnp.int32))
        progs = jax.tree.map(lambda x: x[None], streams.compose(jax.random.key(0), 0, self.comp))
        L = self.dcfg.instr_len
        pool = pool_from_records(rec, progs, z((E, streams.MAX_INSTR, L), jnp.int32),
                                 z((E, streams.MAX_INSTR, L), bool), z((E,), jnp.int32))
        return sample(pool, jax.random.key(0), self.batch_size, self.dcfg)

    def stats(self, capacity: int = 100_000) -> dict[str, normalize.NormStats]:
        """Quantile statistics of every tick's action and proprio of pool 0's training streams (the
        held-out ones excluded; one transfer to the host)."""
        pool = self.pool(0)
        n = int(pool.filled)
        rows = {"action": np.asarray(pool.action[:n]).reshape(-1, mcap_io.NUM_JOINTS),
                "proprio": np.asarray(pool.proprio[:n]).reshape(-1, mcap_io.NUM_JOINTS)}
        return normalize.compute_stats([rows], ("action", "proprio"), capacity=capacity)

    def batch_at(self, k: int, offset: int = 0) -> dict:
        """Micro-batch k (device arrays)."""
        p = k // self.dcfg.live_reuse
        pool = self.pool(p, offset)
        if offset == 0:
            self._last = p
        return self._sample(pool, jax.random.fold_in(jax.random.fold_in(self._key, offset), k))

    def batches(self, start: int) -> "_Batches":
        return _Batches(self, start)

    def val_batches(self, micro_batch: int, limit: int):
        """`limit` validation batches.

        val_streams V > 0: cut with fixed keys from the V held-out streams of the pool of the latest
        training micro-batch (pool 0 before any): no generation; recut at every call (a cheap jitted
        gather, and the pool moves on), deterministic since that pool is a function of the step.
        V = 0: batches of a separate validation pool (streams VAL_OFFSET + i), generated once per run.
        """
        if micro_batch != self.batch_size:
            raise ConfigError(f"train.batch_size: the live source was made for micro-batches of {self.batch_size}, "
                              f"got {micro_batch}")
        if self.val_streams:
            pool, key = self.pool(self._last), jax.random.fold_in(self._key, VAL_OFFSET)
            return [self._val_sample(pool, jax.random.fold_in(key, i)) for i in range(limit)]
        if getattr(self, "_val", None) is None or len(self._val) < limit:
            keep = self._pool
            self._val = [self.batch_at(i, VAL_OFFSET) for i in range(limit)]   # generated once per run
            self._pool = keep   # the training pool stays resident
        return self._val[:limit]


class _Batches:
    """next() -> micro-batch k = start, start + 1, ... of a LiveSource."""

    def __init__(self, src: LiveSource, start: int):
        self.src, self.k = src, int(start)

    def next(self) -> dict:
        b = self.src.batch_at(self.k)
        self.k += 1
        return b

    def close(self) -> None:
        pass
