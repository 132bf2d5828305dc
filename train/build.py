"""`arms data build`: the ARMS dataset from batched oracle rollouts of staged streams.

Each stream is one staged episode (family A, B, C, D in turn) composed by
`sim_mjx.streams`, acted in by the oracle (`sim_mjx.oracle`) with the head
camera on, and written as one MCAP shard with every module's labels. Stream
`i` is a pure function of (seed, i): its program and reset key are folded
from the seed, so a batch's composition never changes what a stream holds,
and an interrupted build resumes by writing only the shards that are not
already complete. Instruction text uses the `train` paraphrases; the held-out
paraphrases are kept for evaluation.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError, DataError
from arms_jax.plumbing.progress import bar
from sim_mjx import language, objects, oracle, streams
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


def stream_family(i: int) -> int:
    """Families cycle A, B, C, D over stream numbers."""
    return i % len(streams.FAMILIES)


def stream_key(seed: int, i: int) -> jax.Array:
    return jax.random.fold_in(jax.random.key(seed), i)


def make_env(sim_cfg) -> DualArmEnv:
    """The dataset's env: the given sim config with the head camera on."""
    return DualArmEnv(dataclasses.replace(sim_cfg, camera=True))


def composer(env: DualArmEnv, stream_cfg) -> streams.Composer:
    comp = streams.Composer(slot_kind=env.scene.slot_kind, length=stream_cfg.ticks,
                            skill_ticks=stream_cfg.skill_ticks)
    comp.check()
    return comp


def programs_for(ids: list[int], seed: int, comp: streams.Composer) -> streams.StreamProgram:
    """Batched programs [B] of the given stream numbers."""
    keys = jnp.stack([jax.random.fold_in(stream_key(seed, i), 0) for i in ids])
    fams = jnp.asarray([stream_family(i) for i in ids], jnp.int32)
    return jax.vmap(lambda k, f: streams.compose(k, f, comp))(keys, fams)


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
    meta = {"stream_id": stream_id(i), "family": streams.FAMILIES[stream_family(i)], "seed": int(seed),
            "index": int(i), "split": split, "templates": split_templates, "config": run_config,
            "code_version": mcap_io.code_version(), "program": prog, "tasks": tasks}
    return mcap_io.StreamRecord(
        rgb=np.asarray(rec.rgb, np.uint8), proprio=np.asarray(rec.proprio, np.float32),
        action=np.asarray(rec.action, np.float32), instructions=_instructions(program, split_templates,
                                                                              instructions_path),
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
        progs = programs_for(pad, seed, self.comp)
        keys = jnp.stack([jax.random.fold_in(stream_key(seed, i), 1) for i in pad])
        state, os = self._start(keys)
        chunks = []
        n_chunks = -(-self.comp.length // CHUNK_TICKS)
        move = (lambda t: jax.tree.map(np.asarray, t)) if to_host else (lambda t: t)  # noqa: E731
        cat = np.concatenate if to_host else jnp.concatenate
        for c in range(n_chunks):
            state, os, recs = self._run(state, os, progs)
            chunks.append(move(recs))
            if on_chunk:  # ticks of this chunk that belong to the episode, for every real stream
                on_chunk(min(CHUNK_TICKS, self.comp.length - c * CHUNK_TICKS) * len(ids))
        recs = jax.tree.map(lambda *xs: cat(xs, axis=1)[:, :self.comp.length], *chunks)
        return move(progs), recs, move(os)


def build(out_dir: str | Path, cfg, *, streams_n: int, batch: int = 8, seed: int = 0,
          instructions_path: Optional[str] = None, progress: bool = True) -> dict[str, Any]:
    """Generate `streams_n` streams into `out_dir` (resuming), index them; returns a summary dict."""
    from arms_jax import config as config_lib
    instructions_path = instructions_path or cfg.stream.instructions
    if streams_n < 1:
        raise ConfigError(f"--streams: expected an int >= 1, got {streams_n}")
    if batch < 1:
        raise ConfigError(f"--batch: expected an int >= 1, got {batch}")
    out = Path(out_dir)
    (out / ds.STREAMS_DIR).mkdir(parents=True, exist_ok=True)
    ids = [stream_id(i) for i in range(streams_n)]
    splits = ds.assign_splits(ids, seed=cfg.data.split_seed, val_fraction=cfg.data.val_fraction)
    todo = []
    for i in range(streams_n):
        path = ds.shard_path(out, stream_id(i))
        try:
            if path.exists():
                ds.check_shard(path)
                continue
        except DataError:
            path.unlink()  # a damaged shard is regenerated
        todo.append(i)
    run_config = config_lib.to_dict(cfg)
    if (out / "config.json").exists() and len(todo) < streams_n:
        # resuming: streams already written must come from the same world and stream program
        old = config_lib.to_dict(config_lib.load(out / "config.json"))
        diff = [f"{sec}.{k}" for sec in ("sim", "stream") for k in run_config[sec]
                if old[sec].get(k) != run_config[sec][k]]
        if diff:
            raise DataError(f"{out}: the streams there were built with different {', '.join(diff)}; "
                            f"build into a new directory or pass the same config")
    config_lib.save(cfg, out / "config.json")
    t0 = time.perf_counter()
    ticks = 0
    if todo:
        builder = Builder(cfg, batch=min(batch, len(todo)))
        with bar(total=len(todo) * builder.comp.length, desc="arms data build", unit="tick",
                 disable=None if progress else True) as pb:
            for b0 in range(0, len(todo), builder.batch):
                part = todo[b0:b0 + builder.batch]
                progs, recs, os = builder.rollout(part, seed, on_chunk=pb.update)
                for j, i in enumerate(part):
                    take = lambda x: x[j]  # noqa: E731
                    rec = to_record(i, seed, jax.tree.map(take, progs), jax.tree.map(take, recs),
                                    jax.tree.map(take, os), run_config, "train", instructions_path,
                                    splits[stream_id(i)])
                    mcap_io.write_stream(ds.shard_path(out, stream_id(i)), rec, jpeg_quality=cfg.data.jpeg_quality)
                    ticks += rec.ticks
    wall = time.perf_counter() - t0
    index = ds.build_index(out, seed=cfg.data.split_seed, val_fraction=cfg.data.val_fraction)
    return {"dir": str(out), "streams": streams_n, "built": len(todo), "skipped": streams_n - len(todo),
            "ticks_built": ticks, "wall_s": wall, "stream_ticks_per_s": ticks / wall if ticks else None,
            "fingerprint": index["fingerprint"]}
