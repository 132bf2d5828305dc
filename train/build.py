"""`arms data build`: the ARMS dataset from batched oracle rollouts of staged streams.

Each stream is one staged episode (families A, B, C, D in turn, or weighted by
`stream.family_weights`) composed by
`sim_mjx.streams`, acted in by the oracle (`sim_mjx.oracle`) with the head
camera on, and written as one MCAP shard with every module's labels. Stream
`i` is a pure function of (seed, i): its program and reset key are folded
from the seed, so a batch's composition never changes what a stream holds,
and an interrupted build resumes by writing only the shards that are not
already complete. Instruction text uses the `train` paraphrases; the held-out
paraphrases are kept for evaluation. Encoding a shard (JPEG frames, some
20 K MCAP messages) is host Python, 0.5-1.5 s per 1300-tick stream, so with
`data.write_processes` N > 0 (`ShardWriter`) N processes encode and write the
shards of one batch while the next batch is generated.

Skill demonstrations (`sim_mjx.skill_demos`, `--skills N`) are built the same
way into the same folder: demo `i` (id `k<i>`, skill `SKILLS[i % 6]`) is a pure
function of (seed, i), acted by the same oracle, written as the same kind of
shard; its family is `skill:<name>` and its meta adds `kind: skill`, `skill`
and the demo's `outcome` (did the target end where it should, by the expected
arm, distractors untouched).
"""
from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import functools
import json
import multiprocessing
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError, DataError
from arms_jax.plumbing.progress import bar
from sim_mjx import language, objects, oracle, skill_demos, streams
from sim_mjx.env import DualArmEnv
from train import dataset as ds
from train import mcap_io

CHUNK_TICKS = 100   # ticks per jitted call: bounds host memory and drives the progress bar
LABELS = ("trigger", "primitive", "collision", "min_dist", "recall_target", "arm_mode", "arm_slot", "arm_dest",
          "slot_obj", "containment", "held_by", "arm_speed", "paused")
_MCAP_KIND = {streams.FG: "foreground", streams.GUARD: "guard"}


def stream_id(i: int) -> str:
    """The id (and shard name) of stream number i."""
    return f"s{i:06d}"


EVEN = (1, 1, 1, 1)   # stream.family_weights' default: A, B, C, D in turn


@functools.lru_cache(maxsize=16)
def family_cycle(weights: tuple[int, ...] = EVEN) -> tuple[int, ...]:
    """The repeating order of families over stream numbers: round r lists (in A..D order) every
    family with weight > r, so (1, 1, 1, 1) -> A B C D and (1, 2, 1, 2) -> A B C D B D (any run of
    consecutive numbers, e.g. one live pool, holds the families close to their weights)."""
    return tuple(f for r in range(max(weights)) for f, w in enumerate(weights) if w > r)


def stream_family(i: int, weights: tuple[int, ...] = EVEN) -> int:
    """The family (index into streams.FAMILIES) of stream number i under `stream.family_weights`."""
    cycle = family_cycle(weights)
    return cycle[i % len(cycle)]


def stream_key(seed: int, i: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), i)


SKILL_PREFIX = ds.SKILL_PREFIX
_SKILL_SALT = 0x7FFFFFFF   # folds skill keys apart from stream keys (no stream has this number)


def skill_id(i: int) -> str:
    """The id (and shard name) of skill demo number i."""
    return f"k{i:06d}"


def skill_of(i: int) -> int:
    """Skills cycle over demo numbers (index into sim_mjx.skill_demos.SKILLS)."""
    return i % len(skill_demos.SKILLS)


def skill_key(seed: int, i: int) -> jax.Array:
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), _SKILL_SALT), i)


def skill_composer(env: DualArmEnv, cfg) -> skill_demos.SkillComposer:
    """The demos' composer: one demo lasts `stream.skill_ticks`; `sim.object_classes` (if set) restricts classes."""
    allowed = tuple(objects.class_id(n) for n in cfg.sim.object_classes) or tuple(range(len(objects.CLASSES)))
    comp = skill_demos.SkillComposer.for_scene(env.scene, length=cfg.stream.skill_ticks, allowed_classes=allowed)
    comp.check()
    return comp


def _compose_batch(ids: list[int], seed: int, key_of, kind_of, compose, comp):
    """compose(key, kind, comp) vmapped over numbers `ids` (key_of(seed, i) folded with 0, kind_of(i))."""
    keys = jnp.stack([jax.random.fold_in(key_of(seed, i), 0) for i in ids])
    kinds = jnp.asarray([kind_of(i) for i in ids], jnp.int32)
    return jax.vmap(lambda k, f: compose(k, f, comp))(keys, kinds)


def demos_for(ids: list[int], seed: int, comp: skill_demos.SkillComposer) -> skill_demos.SkillDemo:
    """Batched skill demos [B] of the given demo numbers."""
    return _compose_batch(ids, seed, skill_key, skill_of, skill_demos.compose, comp)


def make_env(sim_cfg) -> DualArmEnv:
    """The dataset's env: the given sim config with the head camera on."""
    return DualArmEnv(dataclasses.replace(sim_cfg, camera=True))


def composer(env: DualArmEnv, stream_cfg) -> streams.Composer:
    comp = streams.Composer(slot_kind=env.scene.slot_kind, length=stream_cfg.ticks,
                            skill_ticks=stream_cfg.skill_ticks)
    comp.check()
    return comp


def programs_for(ids: list[int], seed: int, comp: streams.Composer,
                 family_weights: tuple[int, ...] = EVEN) -> streams.StreamProgram:
    """Batched programs [B] of the given stream numbers (families by `stream_family`)."""
    return _compose_batch(ids, seed, stream_key, lambda i: stream_family(i, family_weights), streams.compose, comp)


def _instructions(program: streams.StreamProgram, split: str, path: Optional[str]) -> list[dict[str, Any]]:
    p = jax.tree.map(np.asarray, program)
    out = []
    rendered = streams.instructions(program, split, path=path)
    valid = np.flatnonzero(p.in_valid)
    for n, (tick, text, kind) in zip(valid, rendered):
        out.append({"tick": int(tick), "kind": _MCAP_KIND.get(kind, "recall"), "text": text, "slot": int(n),
                    "lang_kind": language.KINDS[kind], "priority": int(p.in_priority[n]),
                    "guard_id": int(n) if kind == streams.GUARD else -1})
    return out


def to_record(i: int, seed: int, program, rec: oracle.TickRecord, final_os: oracle.OracleState,
              run_config: dict, split_templates: str = "train", instructions_path: Optional[str] = None,
              split: str = "train") -> mcap_io.StreamRecord:
    """One env's rollout (host numpy arrays, leading axis T) as a StreamRecord."""
    meta = {"stream_id": stream_id(i), "family": streams.FAMILIES[int(np.asarray(program.family))], "seed": int(seed),
            "index": int(i), "split": split, "templates": split_templates}
    return _record(meta, program, rec, final_os, run_config,
                   _instructions(program, split_templates, instructions_path))


def to_skill_record(i: int, seed: int, demo: skill_demos.SkillDemo, rec: oracle.TickRecord,
                    final_os: oracle.OracleState, run_config: dict, split_templates: str = "train",
                    instructions_path: Optional[str] = None, split: str = "train") -> mcap_io.StreamRecord:
    """One skill demo's rollout (host numpy arrays, leading axis T) as a StreamRecord (same layout)."""
    name = skill_demos.SKILLS[int(np.asarray(demo.skill))]
    d = jax.tree.map(np.asarray, demo)
    meta = {"stream_id": skill_id(i), "family": SKILL_PREFIX + name, "kind": "skill", "skill": name,
            "seed": int(seed), "index": int(i), "split": split, "templates": split_templates,
            "outcome": skill_demos.outcome(demo, rec),
            "targets": {"obj": d.target_obj.tolist(), "dest": d.target_dest.tolist(), "arm": d.target_arm.tolist(),
                        "side": int(d.side), "distractor": d.distractor.tolist()}}
    return _record(meta, demo.program, rec, final_os, run_config,
                   skill_demos.instructions(demo, split_templates, instructions_path))


def _record(meta: dict, program, rec: oracle.TickRecord, final_os: oracle.OracleState, run_config: dict,
            instructions: list[dict[str, Any]]) -> mcap_io.StreamRecord:
    events = []
    for t, a in zip(*np.nonzero(rec.event_valid)):
        events.append({"verb": oracle.VERB_OF_DEST[int(rec.event_dest[t, a])], "arm": int(a),
                       "obj_id": int(rec.event_uid[t, a]), "obj_class": objects.CLASS_NAMES[int(rec.event_class[t, a])],
                       "tick": int(t)})
    labels = {}
    for name in LABELS:
        a = np.asarray(getattr(rec, name))
        labels[name] = a.astype(np.bool_ if a.dtype == np.bool_ else np.float32 if a.dtype.kind == "f" else np.int32)
    prog = {k: np.asarray(v).tolist() for k, v in program._asdict().items()}
    tasks = {k: np.asarray(getattr(final_os, k)).tolist() for k in final_os._fields if k.startswith("task_")}
    meta = {**meta, "config": run_config, "code_version": mcap_io.code_version(), "program": prog, "tasks": tasks}
    return mcap_io.StreamRecord(
        rgb=np.asarray(rec.rgb, np.uint8), proprio=np.asarray(rec.proprio, np.float32),
        action=np.asarray(rec.action, np.float32), instructions=instructions,
        labels=labels, events=events, meta=meta, depth=np.asarray(rec.depth, np.float16),
        seg=np.asarray(rec.seg, np.int16))


class Builder:
    """Batched dataset generation for one run config (compiled once, reused across batches)."""

    def __init__(self, cfg, *, batch: int):
        self.cfg = cfg
        self.env = make_env(cfg.sim)
        self.comp = composer(self.env, cfg.stream)
        self.batch = batch
        self.ocfg = oracle.OracleConfig()
        env, ocfg = self.env, self.ocfg
        self._start = jax.jit(jax.vmap(lambda k: oracle.start(env, k)))
        self._run = jax.jit(jax.vmap(lambda s, o, p: oracle.run(env, ocfg, s, o, p, CHUNK_TICKS)),
                            donate_argnums=(0, 1))

    def rollout(self, ids: list[int], seed: int, on_chunk=None, to_host: bool = True):
        """Roll out streams `ids` (len <= batch; padded by repeating the first). Returns (programs, recs, os).

        to_host=False keeps everything on the device (chunks are concatenated there; train.live
        cuts windows from it without a host round trip); True returns numpy, one transfer per chunk.
        """
        pad = ids + [ids[0]] * (self.batch - len(ids))
        progs = programs_for(pad, seed, self.comp, self.cfg.stream.family_weights)
        keys = jnp.stack([jax.random.fold_in(stream_key(seed, i), 1) for i in pad])
        recs, os = self._roll(progs, keys, self.comp.length, len(ids), on_chunk, to_host)
        return (jax.tree.map(np.asarray, progs) if to_host else progs), recs, os

    def rollout_skills(self, ids: list[int], seed: int, on_chunk=None):
        """Roll out skill demos `ids` (len <= batch; padded like `rollout`). Returns host (demos, recs, os)."""
        comp = self.skill_comp
        pad = ids + [ids[0]] * (self.batch - len(ids))
        demos = demos_for(pad, seed, comp)
        keys = jnp.stack([jax.random.fold_in(skill_key(seed, i), 1) for i in pad])
        recs, os = self._roll(demos.program, keys, comp.length, len(ids), on_chunk, True)
        return jax.tree.map(np.asarray, demos), recs, os

    @functools.cached_property
    def skill_comp(self) -> skill_demos.SkillComposer:
        return skill_composer(self.env, self.cfg)

    def _roll(self, progs, keys, length: int, n_real: int, on_chunk, to_host: bool):
        """`length` ticks of the oracle in programs [batch] from reset `keys`, in CHUNK_TICKS calls."""
        state, os = self._start(keys)
        chunks = []
        n_chunks = -(-length // CHUNK_TICKS)
        move = (lambda t: jax.tree.map(np.asarray, t)) if to_host else (lambda t: t)  # noqa: E731
        cat = np.concatenate if to_host else jnp.concatenate
        for c in range(n_chunks):
            state, os, recs = self._run(state, os, progs)
            chunks.append(move(recs))
            if on_chunk:  # ticks of this chunk that belong to the episode, for every real stream
                on_chunk(min(CHUNK_TICKS, length - c * CHUNK_TICKS) * n_real)
        recs = jax.tree.map(lambda *xs: cat(xs, axis=1)[:, :length], *chunks)
        return recs, move(os)


def _write_failed(path: Path, e: Exception) -> DataError:
    return DataError(f"{path}: writing the shard failed: {type(e).__name__}: {e}")


class ShardWriter:
    """Writes StreamRecords as MCAP shards (`mcap_io.write_stream`, atomic): inline with
    `processes` = 0, else in that many spawned processes, `submit` returning at once until
    `max_pending` shards are in flight (then it waits for the oldest), so host memory stays bounded.
    `on_written(path, {"path", "bytes", "sha256"})` is called in submission order from `submit`,
    `poll` and `drain`; a failed write raises DataError naming the shard there.

        with ShardWriter(4, jpeg_quality=90, max_pending=256) as w:
            w.submit(path, record)      # ... one per stream
            w.drain()                   # every shard on disk
    """

    def __init__(self, processes: int, *, jpeg_quality: int = 90, max_pending: int = 1, on_written=None):
        self.jpeg_quality, self.on_written = jpeg_quality, on_written
        self.max_pending = max(1, max_pending)
        # spawn, not fork: the parent holds JAX's threads, which fork does not copy safely
        self._pool = (cf.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"))
                      if processes else None)
        self._pending: collections.deque = collections.deque()   # (path, future), oldest first

    def submit(self, path: Path, rec: mcap_io.StreamRecord) -> None:
        if self._pool is None:
            try:
                out = mcap_io.write_stream(path, rec, jpeg_quality=self.jpeg_quality)
            except OSError as e:
                raise _write_failed(path, e) from e
            self._done(path, out)
            return
        while len(self._pending) >= self.max_pending:
            self._wait_oldest()
        self._pending.append((path, self._pool.submit(mcap_io.write_stream, path, rec,
                                                      jpeg_quality=self.jpeg_quality)))

    def drain(self) -> None:
        """Wait until every submitted shard is written."""
        while self._pending:
            self._wait_oldest()

    def poll(self) -> None:
        """Report the shards written so far (in submission order) without waiting."""
        while self._pending and self._pending[0][1].done():
            self._wait_oldest()

    def _wait_oldest(self) -> None:
        path, fut = self._pending.popleft()
        try:
            out = fut.result()
        except Exception as e:  # noqa: BLE001 -- re-raised with the shard named
            raise _write_failed(path, e) from e
        self._done(path, out)

    def _done(self, path: Path, out: dict) -> None:
        if self.on_written:
            self.on_written(path, out)

    def close(self) -> None:
        """Stop the processes; shards not yet written are cancelled (a rebuild writes them)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _todo(out: Path, ids: list[str]) -> list[int]:
    """Positions in `ids` whose shard is not complete in `out` (a damaged shard is deleted, to be rebuilt)."""
    todo = []
    for n, sid in enumerate(ids):
        path = ds.shard_path(out, sid)
        try:
            if path.exists():
                ds.check_shard(path)
                continue
        except DataError:
            path.unlink()  # a damaged shard is regenerated
        todo.append(n)
    return todo


def build(out_dir: str | Path, cfg, *, streams_n: int = 0, skills_n: int = 0, batch: int = 8, seed: int = 0,
          instructions_path: Optional[str] = None, skill_instructions: Optional[str] = None,
          progress: bool = True) -> dict[str, Any]:
    """Generate `streams_n` staged streams and `skills_n` skill demos into `out_dir` (resuming), index
    them; returns a summary dict (`built` counts both; `skill_success` maps each skill built now to
    [demos whose outcome is a success, demos])."""
    from arms_jax import config as config_lib
    instructions_path = instructions_path or cfg.stream.instructions
    for name, n in (("--streams", streams_n), ("--skills", skills_n)):
        if not isinstance(n, int) or n < 0:
            raise ConfigError(f"{name}: expected an int >= 0, got {n!r}")
    if streams_n + skills_n < 1:
        raise ConfigError("--streams / --skills: expected at least one stream or skill demo to build, got 0 of each")
    if batch < 1:
        raise ConfigError(f"--batch: expected an int >= 1, got {batch}")
    if skill_instructions is not None:
        skill_demos.templates(skill_instructions)  # a bad file fails before any rollout
    out = Path(out_dir)
    (out / ds.STREAMS_DIR).mkdir(parents=True, exist_ok=True)
    ids = [stream_id(i) for i in range(streams_n)]
    kids = [skill_id(i) for i in range(skills_n)]
    splits = ds.assign_splits(ids + kids, seed=cfg.data.split_seed, val_fraction=cfg.data.val_fraction)
    todo, skill_todo = _todo(out, ids), _todo(out, kids)
    run_config = config_lib.to_dict(cfg)
    if (out / "config.json").exists() and any((out / ds.STREAMS_DIR).glob("*.mcap")):
        # adding to a dataset: what is already written must come from the same world and programs
        old = config_lib.to_dict(config_lib.load(out / "config.json"))
        diff = [f"{sec}.{k}" for sec in ("sim", "stream") for k in run_config[sec]
                if old[sec].get(k) != run_config[sec][k]]
        if diff:
            raise DataError(f"{out}: the streams there were built with different {', '.join(diff)}; "
                            f"build into a new directory or pass the same config")
    config_lib.save(cfg, out / "config.json")
    t0 = time.perf_counter()
    ticks = 0
    success: dict[str, list[int]] = {}
    if todo or skill_todo:
        builder = Builder(cfg, batch=min(batch, max(len(todo), len(skill_todo))))
        total = len(todo) * builder.comp.length + (len(skill_todo) * builder.skill_comp.length if skill_todo else 0)
        jobs = ((todo, builder.rollout, stream_id,
                 lambda i, prog, rec, os: to_record(i, seed, prog, rec, os, run_config, "train", instructions_path,
                                                    splits[stream_id(i)])),
                (skill_todo, builder.rollout_skills, skill_id,
                 lambda i, demo, rec, os: to_skill_record(i, seed, demo, rec, os, run_config, "train",
                                                          skill_instructions, splits[skill_id(i)])))
        quiet = None if progress else True
        procs = cfg.data.write_processes
        with bar(total=total, desc="arms data build", unit="tick", disable=quiet) as pb, \
                bar(total=len(todo) + len(skill_todo), desc="shards written", unit="shard",
                    disable=True if quiet or not procs else None, position=1) as wb, \
                ShardWriter(procs, jpeg_quality=cfg.data.jpeg_quality, max_pending=builder.batch,
                            on_written=lambda *_: wb.update()) as writer:
            for numbers, rollout, id_of, record in jobs:
                for b0 in range(0, len(numbers), builder.batch):
                    part = numbers[b0:b0 + builder.batch]
                    programs, recs, os = rollout(part, seed, on_chunk=lambda n: (pb.update(n), writer.poll()))
                    for j, i in enumerate(part):
                        take = lambda x: x[j]  # noqa: E731
                        rec = record(i, *(jax.tree.map(take, t) for t in (programs, recs, os)))
                        writer.submit(ds.shard_path(out, id_of(i)), rec)
                        ticks += rec.ticks
                        if "skill" in rec.meta:
                            tally = success.setdefault(rec.meta["skill"], [0, 0])
                            tally[0] += int(rec.meta["outcome"]["success"])
                            tally[1] += 1
            writer.drain()
    wall = time.perf_counter() - t0
    index = ds.build_index(out, seed=cfg.data.split_seed, val_fraction=cfg.data.val_fraction)
    built = len(todo) + len(skill_todo)
    return {"dir": str(out), "streams": streams_n, "skills": skills_n, "built": built,
            "streams_built": len(todo), "skills_built": len(skill_todo),
            "skipped": streams_n + skills_n - built, "skill_success": {k: success[k] for k in skill_demos.SKILLS if k in success},
            "ticks_built": ticks, "wall_s": wall, "stream_ticks_per_s": ticks / wall if ticks else None,
            "fingerprint": index["fingerprint"]}


def skill_summary(dataset_dir: str | Path) -> dict[str, Any]:
    """Per skill of a dataset's demos: demos, train / val, ticks and how many succeeded (their
    `outcome`, read from each shard's metadata). Streams are not counted; {} without demos."""
    d = Path(dataset_dir)
    out: dict[str, dict[str, Any]] = {}
    for e in ds.load_index(d)["streams"]:
        if ds.shard_kind(e["family"]) != "skill":
            continue
        name = e["family"][len(SKILL_PREFIX):]
        row = out.setdefault(name, {"demos": 0, "train": 0, "val": 0, "ticks": 0, "success": 0})
        row["demos"] += 1
        row[e["split"]] += 1
        row["ticks"] += e["ticks"]
        try:
            meta = json.loads(mcap_io.read_metadata(d / e["file"])["arms.meta"]["json"])
        except (KeyError, ValueError) as err:
            raise DataError(f"{d / e['file']}: metadata arms.meta is missing or not JSON ({err})") from None
        row["success"] += int(bool(meta.get("outcome", {}).get("success", False)))
    order = {n: i for i, n in enumerate(skill_demos.SKILLS)}
    return dict(sorted(out.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))


def format_skill_summary(skills: dict[str, Any]) -> str:
    """`skill_summary` as a text table ('' when there are no demos)."""
    if not skills:
        return ""
    out = ["| skill | demos | train | val | ticks | success |", "|---|---|---|---|---|---|"]
    for name, r in skills.items():
        out.append(f"| {name} | {r['demos']} | {r['train']} | {r['val']} | {r['ticks']} | "
                   f"{r['success']}/{r['demos']} |")
    n, ok = sum(r["demos"] for r in skills.values()), sum(r["success"] for r in skills.values())
    out.append(f"| all | {n} | {sum(r['train'] for r in skills.values())} | "
               f"{sum(r['val'] for r in skills.values())} | {sum(r['ticks'] for r in skills.values())} | {ok}/{n} |")
    return "\n".join(out) + "\n"
