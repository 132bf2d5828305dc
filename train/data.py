"""Training-window loader over an ARMS dataset folder (see train/dataset.py).

One sample is a stream and a tick t. It holds the head-camera frame(s) at t (and
`frames-1` earlier ones, `frame_stride` apart), proprio at t, the instructions
active at t as tokens, the action chunk a[t : t+H] (padded with the last action and
masked past the stream end), every label at t, and the K most recent completed
self-actions up to t (for memory supervision).

Order: streams are visited in a seeded random order per epoch, `resident_streams`
at a time, their ticks interleaved at random into a shuffle buffer of
`shuffle_buffer` samples (with `decision_fraction` > 0 a stream's decision ticks,
where an arm begins a task, come round again until they are about that fraction of
its ticks: `decision_repeats`); the same seed gives the same batches whatever the worker
count or kind. JPEG decoding runs in background workers (threads: OpenCV releases
the GIL; or processes), `prefetch` batches ahead; shard files are read and parsed
ahead on a separate thread, or in `read_processes` processes (parsing an MCAP shard
is Python-bound, about 0.3 s per 1000 ticks on one core).

A shard that fails its checksum or cannot be read is skipped with a warning and
counted (`Loader.skipped`), or raises DataError with `strict`.
"""
from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import multiprocessing
import threading
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from arms_jax.plumbing.errors import DataError
from train import dataset as ds
from train import mcap_io
from train.config import DataConfig

KIND_IDS = {k: i for i, k in enumerate(mcap_io.INSTRUCTION_KINDS)}  # foreground 0, guard 1, recall 2
# Per-slot recall query fields (arms_jax.memory.Query, as arms_jax.observation.parse_queries reads the
# stream program): batch field name -> (Query field, default for slots without a query).
QUERY_FIELDS = {"instr_q_verb": ("verb", -1), "instr_q_class": ("obj_class", -1), "instr_q_arm": ("arm", -1),
                "instr_q_k": ("k", -1), "instr_q_from_last": ("from_last", False), "instr_q_active": ("active", False)}


BEGIN = 1   # the "begin" id of the arm_mode label (models.heads.ARM_MODES, sim_mjx.oracle.MODES)


def decision_ticks(arm_mode: np.ndarray) -> np.ndarray:
    """arm_mode [..., T, 2] (the per-arm mode label; numpy or jax) -> bool [..., T]: ticks where some arm
    begins a task."""
    return (arm_mode == BEGIN).any(-1)


def decision_repeats(is_decision: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A stream's tick order for one epoch: every tick once, plus decision ticks repeated so that
    about `fraction` of the order are decision ticks (`data.decision_fraction`); shuffled by rng.

    is_decision bool [T] -> i64 [T + extra]. No decision ticks (or fraction 0): a permutation of T.
    """
    T = is_decision.shape[0]
    dec = np.flatnonzero(is_decision)
    extra = 0
    if len(dec) and fraction > 0:
        extra = max(0, int(np.ceil((fraction * T - len(dec)) / (1.0 - fraction))))
    order = np.concatenate([np.arange(T), dec[np.arange(extra) % len(dec)] if extra else np.zeros(0, np.int64)])
    return rng.permutation(order)


@dataclasses.dataclass(frozen=True)
class Visit:
    """Part of one stream for a loader to read: slices `chunks` of the `of` near-equal slices of the
    stream's tick order drawn with `order_seed` (a permutation, or `decision_repeats` of its ticks)."""
    stream: int                 # index into the split's streams
    order_seed: int
    chunks: tuple[int, ...]
    of: int


def plan_visits(ticks: Sequence[int], samples: int, cfg: DataConfig, seed: int, segment: int) -> list[Visit]:
    """The visits that fill segment `segment` (of `samples` samples each) of a run over streams of `ticks`.

    Each stream's epoch-e tick order (seeded by seed, e, stream) is cut into ceil(its samples /
    `cfg.visit_ticks`) slices; the slices of all streams form one epoch's units, in a seeded
    order per epoch, and segment s takes the next units of that sequence (as many as its
    samples fill). So a short run reads a little of every stream rather than all of a few, and
    the segments of an epoch read every tick once (repeats as `decision_repeats` adds them).
    Units of one stream and epoch in a segment merge into one visit; visits come in sequence order.
    """
    if not ticks:
        raise DataError("plan_visits: no streams")
    per = np.asarray(ticks, np.float64) / (1.0 - cfg.decision_fraction)   # samples per stream per epoch
    of = np.maximum(1, np.ceil(per / cfg.visit_ticks)).astype(int)
    owner = np.repeat(np.arange(len(ticks)), of)
    chunk = np.concatenate([np.arange(c) for c in of])
    U = len(owner)
    per_unit = per.sum() / U
    m = max(1, int(np.ceil(samples / per_unit)))
    lo, hi = segment * m, (segment + 1) * m
    groups: dict[tuple[int, int], list[int]] = {}
    for epoch in range(lo // U, (hi - 1) // U + 1):
        perm = np.random.default_rng(np.random.SeedSequence([int(seed), 1, epoch])).permutation(U)
        for u in perm[max(lo - epoch * U, 0):min(hi - epoch * U, U)]:
            groups.setdefault((epoch, int(owner[u])), []).append(int(chunk[u]))
    return [Visit(i, int(np.random.SeedSequence([int(seed), 2, e, i]).generate_state(1)[0]), tuple(sorted(cs)),
                  int(of[i])) for (e, i), cs in groups.items()]


# ---------------------------------------------------------------- text encoding

def _byte_encode(text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """UTF-8 bytes shifted by one (0 is padding), truncated to max_len."""
    b = np.frombuffer(text.encode("utf-8"), np.uint8)[:max_len].astype(np.int32) + 1
    ids = np.zeros(max_len, np.int32)
    ids[:len(b)] = b
    return ids, np.arange(max_len) < len(b)


def text_encoder() -> Callable[[str, int], tuple[np.ndarray, np.ndarray]]:
    """The instruction encoder `encode(text, max_len) -> (ids i32[L], mask bool[L])`: the
    project tokenizer (models.tokenizer.encode) when present, else a byte encoding."""
    try:
        from models.tokenizer import encode, warn_if_cut
    except ImportError:
        return _byte_encode

    def project_encode(text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
        warn_if_cut(text, max_len, 3, "data.instr_len")   # BOS, EOS and the kind tag train.batch inserts
        ids, mask = encode(text, max_len)
        return np.asarray(ids, np.int32), np.asarray(mask, bool)
    return project_encode


# ---------------------------------------------------------------- one stream, ready to sample

@dataclasses.dataclass
class _Stream:
    """A shard turned into arrays that make sampling a tick cheap."""
    index: int                    # position in the split's sorted stream list
    ticks: int
    jpeg: list[bytes]
    proprio: np.ndarray           # f32[T, 14]
    action: np.ndarray            # f32[T, 14]
    labels: dict[str, np.ndarray]
    instr_tick: np.ndarray        # i32[N] sorted
    instr_kind: np.ndarray        # i32[N]
    instr_guard: np.ndarray       # i32[N] (-1 if none)
    instr_ids: np.ndarray         # i32[N, L]
    instr_mask: np.ndarray        # bool[N, L]
    ev: np.ndarray                # i32[E, 5] (verb, arm, obj_id, obj_class, tick), sorted by tick
    instr_slot: np.ndarray        # i32[N] fixed instruction slot (-1: assign newest-first)
    seg: Optional[np.ndarray] = None  # i16[T, H, W] segmentation codes, if the dataset has them
    query: Optional[dict[str, np.ndarray]] = None  # QUERY_FIELDS name -> [N] per instruction, if known


def _queries(meta: dict, instr: list[dict]) -> Optional[dict[str, np.ndarray]]:
    """Each instruction's recall query from the stream program in `meta` (None without a program or
    program slots): the policy parses the same query from the same program at evaluation."""
    prog = meta.get("program")
    if not prog or not instr or any(int(d.get("slot", -1)) < 0 for d in instr):
        return None
    from arms_jax.observation import parse_queries
    from sim_mjx import streams
    try:
        program = streams.StreamProgram(**{k: np.asarray(prog[k]) for k in streams.StreamProgram._fields})
    except (KeyError, TypeError) as e:
        raise DataError(f"meta.program: expected the fields of sim_mjx.streams.StreamProgram ({e})") from None
    q = parse_queries(program)
    slots = np.array([int(d["slot"]) for d in instr])
    return {name: np.asarray(getattr(q, f))[slots] for name, (f, _) in QUERY_FIELDS.items()}


def _prepare(path: Path, entry: dict, index: int, cfg: DataConfig, vocab: dict[str, dict[str, int]],
             encode: Callable) -> _Stream:
    digest = mcap_io.file_sha256(path) if path.exists() else None
    if digest is None:
        raise DataError(f"{path}: file listed in the index is missing")
    if digest != entry["sha256"]:
        raise DataError(f"{path}: sha256 does not match the index (file changed or corrupt)")
    sh = mcap_io.read_shard(path)
    if sh.ticks != entry["ticks"]:
        raise DataError(f"{path}: {sh.ticks} ticks, index says {entry['ticks']}")
    instr = sorted(sh.instructions, key=lambda d: d["tick"])
    L = cfg.instr_len
    enc = [encode(str(d["text"]), L) for d in instr]
    events = sorted(sh.events, key=lambda d: d["tick"])
    ev = np.array([[vocab["verb"].get(str(e["verb"]), -1), int(e["arm"]), int(e["obj_id"]),
                    vocab["obj_class"].get(str(e["obj_class"]), -1), int(e["tick"])] for e in events],
                  np.int32).reshape(-1, 5)
    return _Stream(
        index=index, ticks=sh.ticks, jpeg=sh.jpeg, proprio=sh.proprio, action=sh.action, labels=sh.labels,
        instr_tick=np.array([d["tick"] for d in instr], np.int32),
        instr_kind=np.array([KIND_IDS[d["kind"]] for d in instr], np.int32),
        instr_guard=np.array([int(d.get("guard_id", -1)) for d in instr], np.int32),
        instr_ids=np.stack([e[0] for e in enc]) if enc else np.zeros((0, L), np.int32),
        instr_mask=np.stack([e[1] for e in enc]) if enc else np.zeros((0, L), bool),
        ev=ev, instr_slot=np.array([int(d.get("slot", -1)) for d in instr], np.int32), seg=sh.seg,
        query=_queries(sh.meta, instr))


def _reader_process_init() -> None:
    """A reader process computes on the CPU only: the recall queries are parsed with jax.numpy, and a
    process that opened the accelerator would claim its memory beside the training process."""
    import jax
    jax.config.update("jax_platforms", "cpu")


def _read_stream(path: Path, entry: dict, index: int, cfg: DataConfig, vocab: dict[str, dict[str, int]],
                 image_shape: tuple, label_specs: dict) -> tuple[int, "_Stream | DataError"]:
    """(index, the prepared stream) of one shard, checked against the split's frame shape and label
    specs; (index, DataError) if it cannot be used. Top level, so reader processes can run it."""
    try:
        s = _prepare(path, entry, index, cfg, vocab, text_encoder())
        if s.jpeg and mcap_io.decode_jpeg(s.jpeg[0]).shape != image_shape:
            raise DataError(f"{path}: frames are not {image_shape} like the rest of the split")
        for n, (shape, dt) in label_specs.items():
            got = s.labels.get(n)
            if got is None or got.shape[1:] != shape or got.dtype.name != dt:
                raise DataError(f"{path}: label {n!r} is not {dt}{list(shape)} like the rest of the split")
        return index, s
    except DataError as err:
        return index, err  # reported by the sampler, in order


def _nbytes(s: _Stream) -> int:
    arrays = [s.proprio, s.action, *s.labels.values(), s.instr_ids, s.instr_mask, s.ev]
    return sum(len(b) for b in s.jpeg) + sum(a.nbytes for a in arrays) + (0 if s.seg is None else s.seg.nbytes)


class StreamCache:
    """Prepared streams kept between loaders (least recently used first out), at most `max_bytes`.

    A training run opens one loader per checkpoint segment and visits each stream in slices
    (`plan_visits`), so without it a stream's shard would be read, checked and parsed again at
    every visit. Keyed by the stream's index in the split: share one cache only between loaders
    of the same dataset, split and data config.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes, self.bytes = int(max_bytes), 0
        self._items: collections.OrderedDict[int, tuple[_Stream, int]] = collections.OrderedDict()  # (stream, bytes)
        self._lock = threading.Lock()

    def get(self, index: int) -> Optional[_Stream]:
        with self._lock:
            item = self._items.get(index)
            if item is None:
                return None
            self._items.move_to_end(index)
            return item[0]

    def put(self, s: _Stream) -> None:
        n = _nbytes(s)
        with self._lock:
            if n > self.max_bytes or s.index in self._items:
                return
            self._items[s.index] = (s, n)
            self.bytes += n
            while self.bytes > self.max_bytes:
                self.bytes -= self._items.popitem(last=False)[1][1]


def decode_frames(jpegs: list[bytes]) -> np.ndarray:
    """u8[N, H, W, 3] from N JPEG frames (the work the background workers do)."""
    return np.stack([mcap_io.decode_jpeg(b) for b in jpegs])


# ---------------------------------------------------------------- the loader

class Loader:
    """Iterator of fixed-shape numpy batches (dicts) from one split of a dataset.

    Batch fields (B = batch_size, F = cfg.frames, I = cfg.max_instructions,
    L = cfg.instr_len, H = cfg.horizon, K = cfg.history):
      rgb u8[B,F,H_img,W_img,3], frame_mask bool[B,F] (False: before tick 0, tick 0 repeated),
      proprio f32[B,14],
      instr_ids i32[B,I,L], instr_mask bool[B,I,L], instr_valid bool[B,I],
      instr_kind i32[B,I] (0 foreground, 1 guard, 2 recall, -1 empty),
      instr_guard i32[B,I] (guard_id or -1), instr_age i32[B,I] (ticks since issued),
      action f32[B,H,14], action_mask bool[B,H],
      labels: {name: [B, *label_shape]} at tick t,
      hist_verb, hist_arm, hist_obj_id, hist_obj_class, hist_tick i32[B,K], hist_valid bool[B,K]
        (newest last; verb / class ids index `vocab`),
      tick i32[B], stream i32[B] (index into `stream_ids`), valid bool[B] (False: padding
        of a final partial batch when `epochs` is finite),
      seg i16[B,F,H_img,W_img] segmentation codes (only when every stream has them),
      instr_q_verb, instr_q_class, instr_q_arm, instr_q_k i32[B,I], instr_q_from_last,
        instr_q_active bool[B,I]: each slot's recall query (arms_jax.memory.Query fields, parsed
        from the stream program; -1 / False where the program is unknown or the slot holds none).
    Instructions that carry a `slot` field (the stream composer's instruction index,
    which per-instruction labels such as `trigger` are indexed by) go to that slot.
    Otherwise slot 0 holds the latest foreground instruction issued at or before t and
    slots 1.. the newest guard / recall instructions in issue order.

    visits: read these parts of streams (`plan_visits`), in this order, instead of every tick of
    every stream in a seeded order (each further epoch reads them again). cache: a StreamCache
    to take prepared streams from and put them in (shared by a run's segment loaders).
    """

    def __init__(self, dataset_dir: str | Path, cfg: DataConfig, *, batch_size: int, split: Optional[str] = "train",
                 seed: int = 0, epochs: Optional[int] = None, shuffle: bool = True,
                 strict: Optional[bool] = None, visits: Optional[Sequence[Visit]] = None,
                 cache: Optional[StreamCache] = None):
        self.dir = Path(dataset_dir)
        self.cfg, self.batch_size, self.seed = cfg, int(batch_size), int(seed)
        self.epochs, self.shuffle = epochs, shuffle
        self.strict = cfg.strict if strict is None else strict
        if self.batch_size < 1:
            raise DataError(f"batch_size: expected an int >= 1, got {batch_size!r}")
        self.index = ds.load_index(self.dir)
        self.entries = ds.select(self.index, split)
        if not self.entries:
            raise DataError(f"{self.dir / ds.INDEX_NAME}: no streams in split {split!r}")
        self.stream_ids = [e["id"] for e in self.entries]
        self.visits = None if visits is None else list(visits)
        self.cache = cache
        if self.visits is not None:
            bad = [v for v in self.visits if not 0 <= v.stream < len(self.entries) or v.of < 1
                   or not v.chunks or not all(0 <= c < v.of for c in v.chunks)]
            if bad or not self.visits:
                raise DataError(f"visits: expected visits of the {len(self.entries)} streams of split {split!r} "
                                f"with chunks in 0..of-1, got {bad[:3] if bad else 'none'}")
        ref = self.entries[0]
        self.image_shape = (int(ref["height"]), int(ref["width"]), 3)
        self.label_specs = {n: (tuple(s["shape"]), s["dtype"]) for n, s in sorted(ref["labels"].items())}
        self.has_seg = all(e.get("has_seg", False) for e in self.entries)
        verbs, classes = set(), set()
        for e in self.index["streams"]:  # vocabularies over all splits, so train and val agree
            verbs |= set(e["summary"].get("event_verbs", {}))
            classes |= set(e["summary"].get("event_classes", {}))
        self.vocab = {"verb": {v: i for i, v in enumerate(sorted(verbs))},
                      "obj_class": {c: i for i, c in enumerate(sorted(classes))}}
        self.encode = text_encoder()  # the instruction encoder the shard reads use (readers call their own)
        self._inflight: dict[int, cf.Future] = {}  # stream index -> its read, until taken
        self.skipped = 0
        self.bad_shards: dict[str, str] = {}
        self.epoch = 0
        self._rng = np.random.default_rng(self.seed)
        self._decoder = self._make_decoder()
        self._reader = (cf.ProcessPoolExecutor(cfg.read_processes, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_reader_process_init)
                        if cfg.read_processes else cf.ThreadPoolExecutor(1, thread_name_prefix="arms-shard-read"))
        self._batches = self._batch_iter()

    # -- shapes

    def spec(self) -> dict[str, Any]:
        """name -> (shape, dtype) of every batch field (labels nested), for building abstract inputs."""
        B, c = self.batch_size, self.cfg
        I, L, K, H = c.max_instructions, c.instr_len, c.history, c.horizon
        i32, b = np.dtype(np.int32), np.dtype(bool)
        out: dict[str, Any] = {
            "rgb": ((B, c.frames, *self.image_shape), np.dtype(np.uint8)), "frame_mask": ((B, c.frames), b),
            "proprio": ((B, mcap_io.NUM_JOINTS), np.dtype(np.float32)),
            "instr_ids": ((B, I, L), i32), "instr_mask": ((B, I, L), b), "instr_valid": ((B, I), b),
            "instr_kind": ((B, I), i32), "instr_guard": ((B, I), i32), "instr_age": ((B, I), i32),
            "action": ((B, H, mcap_io.NUM_JOINTS), np.dtype(np.float32)), "action_mask": ((B, H), b),
            "labels": {n: ((B, *shape), np.dtype(dt)) for n, (shape, dt) in self.label_specs.items()},
            "tick": ((B,), i32), "stream": ((B,), i32), "valid": ((B,), b)}
        for f in ("verb", "arm", "obj_id", "obj_class", "tick"):
            out[f"hist_{f}"] = ((B, K), i32)
        out["hist_valid"] = ((B, K), b)
        for name, (_, default) in QUERY_FIELDS.items():
            out[name] = ((B, I), b if isinstance(default, bool) else i32)
        if self.has_seg:
            out["seg"] = ((B, c.frames, *self.image_shape[:2]), np.dtype(np.int16))
        return out

    # -- workers

    def _make_decoder(self):
        c = self.cfg
        if c.workers == 0:
            return None
        if c.worker_kind == "process":
            # spawn, not fork: the parent may hold JAX's threads, which fork does not copy safely.
            return cf.ProcessPoolExecutor(c.workers, mp_context=multiprocessing.get_context("spawn"))
        return cf.ThreadPoolExecutor(c.workers, thread_name_prefix="arms-jpeg")

    def close(self) -> None:
        """Stop the workers (pending work is cancelled)."""
        for ex in (self._decoder, self._reader):
            if ex is not None:
                ex.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self

    def __next__(self) -> dict[str, Any]:
        return next(self._batches)

    # -- sampling order

    def _load(self, i: int) -> cf.Future:
        """A future of (i, prepared stream or DataError): from the cache, else read by the reader pool."""
        if self.cache is not None and (s := self.cache.get(i)) is not None:
            done: cf.Future = cf.Future()
            done.set_result((i, s))
            return done
        if (fut := self._inflight.get(i)) is not None:  # read ahead already (a stream visited twice in a row)
            return fut
        e = self.entries[i]
        fut = self._reader.submit(_read_stream, self.dir / e["file"], e, i, self.cfg, self.vocab,
                                  self.image_shape, self.label_specs)
        self._inflight[i] = fut
        return fut

    def _streams_of_epoch(self) -> Iterator[tuple[_Stream, Optional[Visit]]]:
        """Good streams of one epoch in (seeded) order, each with its visit (None: all its ticks);
        shards are read one ahead."""
        if self.visits is not None:
            plan = [(v.stream, v) for v in self.visits]
        else:
            order = self._rng.permutation(len(self.entries)) if self.shuffle else range(len(self.entries))
            plan = [(int(i), None) for i in order]
        plan = [(i, v) for i, v in plan if self.entries[i]["id"] not in self.bad_shards]
        if not plan:
            raise DataError(f"{self.dir}: no readable streams left ({self.skipped} bad shards skipped)")
        pending = collections.deque()
        ahead = max(1, min(2, self.cfg.resident_streams), self.cfg.read_processes)
        for i, v in plan:
            pending.append((self._load(i), v))
            if len(pending) > ahead:
                yield from self._take(*pending.popleft())
        while pending:
            yield from self._take(*pending.popleft())

    def _ticks(self, s: _Stream, visit: Optional[Visit]) -> np.ndarray:
        """The order in which one visit of a stream serves its ticks."""
        rng = self._rng if visit is None else np.random.default_rng(visit.order_seed)
        if not self.shuffle:
            order = np.arange(s.ticks)
        elif self.cfg.decision_fraction > 0:
            order = decision_repeats(decision_ticks(s.labels["arm_mode"]), self.cfg.decision_fraction, rng)
        else:
            order = rng.permutation(s.ticks)
        if visit is None:
            return order
        parts = np.array_split(order, visit.of)
        return np.concatenate([parts[c] for c in visit.chunks])

    def _take(self, fut: cf.Future, visit: Optional[Visit]) -> Iterator[tuple[_Stream, Optional[Visit]]]:
        i, s = fut.result()
        if self._inflight.get(i) is fut:
            del self._inflight[i]
        if self.cache is not None and isinstance(s, _Stream):
            self.cache.put(s)
        if isinstance(s, DataError):
            if self.strict:
                raise s
            self.bad_shards[self.entries[i]["id"]] = str(s)
            self.skipped += 1
            warnings.warn(f"skipping bad shard ({self.skipped} so far): {s}", RuntimeWarning, stacklevel=3)
            return
        yield s, visit

    def _samples(self) -> Iterator[tuple[_Stream, int]]:
        """(stream, tick) pairs: interleaved across resident streams, through the shuffle buffer."""
        while self.epochs is None or self.epoch < self.epochs:
            streams = self._streams_of_epoch()
            active: list[list] = []
            buf: list[tuple[_Stream, int]] = []
            size = self.cfg.shuffle_buffer if self.shuffle else 0
            while True:
                while len(active) < self.cfg.resident_streams:
                    got = next(streams, None)
                    if got is None:
                        break
                    ticks = self._ticks(*got)
                    if len(ticks):
                        active.append([got[0], ticks, 0])
                if not active:
                    break
                k = int(self._rng.integers(len(active))) if self.shuffle else 0
                s, ticks, pos = active[k]
                item = (s, int(ticks[pos]))
                active[k][2] += 1
                if active[k][2] == len(ticks):
                    active.pop(k)
                if len(buf) < size:
                    buf.append(item)
                    continue
                if size:
                    j = int(self._rng.integers(size))
                    item, buf[j] = buf[j], item
                yield item
            for j in (self._rng.permutation(len(buf)) if buf else ()):
                yield buf[j]
            self.epoch += 1

    # -- batch assembly

    def _batch_iter(self) -> Iterator[dict[str, Any]]:
        samples = self._samples()
        inflight: collections.deque = collections.deque()
        exhausted = False
        while True:
            while not exhausted and len(inflight) < self.cfg.prefetch:
                items = []
                for _ in range(self.batch_size):
                    it = next(samples, None)
                    if it is None:
                        exhausted = True
                        break
                    items.append(it)
                if not items:
                    break
                batch, jpegs = self._assemble(items)
                fut = self._decoder.submit(decode_frames, jpegs) if self._decoder else None
                inflight.append((batch, jpegs, fut))
            if not inflight:
                return
            batch, jpegs, fut = inflight.popleft()
            frames = fut.result() if fut is not None else decode_frames(jpegs)
            if frames.shape[1:] != self.image_shape:
                raise DataError(f"{self.dir}: decoded frames have shape {frames.shape[1:]}, "
                                f"expected {self.image_shape}")
            batch["rgb"] = frames.reshape(self.batch_size, self.cfg.frames, *self.image_shape)
            yield batch

    def _assemble(self, items: list[tuple[_Stream, int]]) -> tuple[dict[str, Any], list[bytes]]:
        """Every field but the decoded frames, plus the B*F JPEGs to decode (padding repeats item 0)."""
        c, B = self.cfg, self.batch_size
        spec = self.spec()
        out = {k: np.zeros(*v) for k, v in spec.items() if k not in ("labels", "rgb")}
        out["labels"] = {n: np.zeros(*v) for n, v in spec["labels"].items()}
        for k in ("instr_kind", "instr_guard", "hist_verb", "hist_arm", "hist_obj_id", "hist_obj_class",
                  "hist_tick", *(n for n, (_, d) in QUERY_FIELDS.items() if d == -1)):
            out[k][:] = -1
        jpegs: list[bytes] = []
        H, I, K = c.horizon, c.max_instructions, c.history
        offsets = (np.arange(c.frames) - (c.frames - 1)) * c.frame_stride
        for b in range(B):
            s, t = items[b] if b < len(items) else items[0]
            out["valid"][b] = b < len(items)
            out["tick"][b], out["stream"][b] = t, s.index
            ft = t + offsets
            out["frame_mask"][b] = ft >= 0
            jpegs.extend(s.jpeg[max(0, int(x))] for x in ft)
            if self.has_seg:
                out["seg"][b] = s.seg[np.maximum(ft, 0)]
            out["proprio"][b] = s.proprio[t]
            at = t + np.arange(H)
            out["action_mask"][b] = at < s.ticks
            out["action"][b] = s.action[np.minimum(at, s.ticks - 1)]
            for n, arr in s.labels.items():
                if n in out["labels"]:
                    out["labels"][n][b] = arr[t]
            n_issued = int(np.searchsorted(s.instr_tick, t, side="right"))
            kinds = s.instr_kind[:n_issued]
            fg = np.flatnonzero(kinds == KIND_IDS["foreground"])
            others = np.flatnonzero(kinds != KIND_IDS["foreground"])
            fixed = s.instr_slot[:n_issued]
            if len(fixed) and (fixed >= 0).all():
                keep = fixed < I
                placed = list(zip(fixed[keep].tolist(), np.flatnonzero(keep).tolist()))
            else:
                chosen = [int(fg[-1])] if len(fg) else []
                room = I - len(chosen)
                chosen += [int(x) for x in others[len(others) - room:]] if room else []
                placed = list(enumerate(chosen))
            for slot, j in placed:
                out["instr_ids"][b, slot] = s.instr_ids[j]
                out["instr_mask"][b, slot] = s.instr_mask[j]
                out["instr_valid"][b, slot] = True
                out["instr_kind"][b, slot] = s.instr_kind[j]
                out["instr_guard"][b, slot] = s.instr_guard[j]
                out["instr_age"][b, slot] = t - s.instr_tick[j]
                if s.query is not None:
                    for name in QUERY_FIELDS:
                        out[name][b, slot] = s.query[name][j]
            if K:
                n_done = int(np.searchsorted(s.ev[:, 4], t, side="right"))
                past = s.ev[max(0, n_done - K):n_done]
                m = len(past)
                if m:
                    for col, f in enumerate(("verb", "arm", "obj_id", "obj_class", "tick")):
                        out[f"hist_{f}"][b, K - m:] = past[:, col]
                    out["hist_valid"][b, K - m:] = True
        return out, jpegs
