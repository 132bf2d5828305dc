"""Checkpoints: atomic, pruned, bit-exact, and checked against the tree they are loaded into.

A checkpoint root holds one directory per saved step and a pointer file::

    RUN/checkpoints/
      step_000001000/
        arrays.safetensors   every array leaf, named "<tree>/<key path>" (arms_jax.treepaths)
        meta.json            step, resolved config, normalisation stats, dataset fingerprint,
                             tree names, which leaves are PRNG keys (and their impl)
      step_000002000/ ...
      latest                 "step_000002000": the newest complete checkpoint

Atomicity: a save writes everything into a hidden temp directory, fsyncs it,
renames it to `step_<n>` (one atomic rename), and only then rewrites `latest`
(atomic_write_text). Older checkpoints are pruned after that. A process killed
at any moment leaves either the old or the new checkpoint reachable; a stale
temp directory of a dead writer is removed by the next save. `latest()`
trusts the pointer when it names a complete directory and otherwise falls
back to the highest complete step. (Re-saving a step that already exists is
the one case with a window, between two renames, where that step is absent;
every other checkpoint stays loadable throughout.)

Typed PRNG keys (`jax.random.key`) are stored as their `key_data` (uint32) and
re-wrapped with the recorded impl on restore; legacy uint32 keys are plain
arrays. Arrays must be fully addressable (single-process runs).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import tensorfile
from arms_jax.plumbing.errors import CheckpointError
from arms_jax.plumbing.rundir import atomic_write_json, atomic_write_text
from arms_jax.treepaths import SEP, named_leaves

PathLike = Union[str, os.PathLike]
FORMAT = "arms-jax-checkpoint"
VERSION = 1
ARRAYS = "arrays.safetensors"
META = "meta.json"
LATEST = "latest"
_STEP_RE = re.compile(r"^step_(\d+)$")
_TMP_RE = re.compile(r"^\.tmp-step_\d+-(\d+)-[0-9a-f]+$")


@dataclasses.dataclass
class Checkpoint:
    """What `restore` returns. trees: name -> pytree of arrays (see `_place`); the rest as saved."""
    step: int
    trees: dict[str, Any]
    config: dict
    norm_stats: dict
    fingerprint: str
    path: Path


def step_dir(directory: PathLike, step: int) -> Path:
    return Path(directory) / f"step_{step:09d}"


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _host_arrays(trees: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, str], dict[str, list[str]]]:
    """Flatten named trees to {full name: numpy array}, {full name: key impl}, {tree: [names]}."""
    arrays, keys, listing = {}, {}, {}
    for tree_name, tree in trees.items():
        if not tree_name or SEP in tree_name:
            raise CheckpointError(f"checkpoint tree name {tree_name!r}: expected a non-empty name without '/'")
        listing[tree_name] = []
        for path, leaf in named_leaves(tree):
            name = f"{tree_name}{SEP}{path}" if path else tree_name
            if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
                raise CheckpointError(f"{name}: expected a fully addressable array (single-process save)")
            if _is_key(leaf):
                keys[name] = str(jax.random.key_impl(leaf))
                leaf = jax.random.key_data(leaf)
            arrays[name] = np.asarray(jax.device_get(leaf))
            listing[tree_name].append(name)
    return arrays, keys, listing


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def save(directory: PathLike, step: int, trees: Mapping[str, Any], *, config: Optional[Mapping] = None,
         norm_stats: Optional[Mapping] = None, fingerprint: str = "", keep: Optional[int] = 3) -> Path:
    """Save `trees` (e.g. {"params": p, "opt_state": s, "rng": key}) as checkpoint `step`.

    config: the resolved run config as a JSON-able dict; norm_stats: JSON-able dict
    (train.normalize.stats_to_json); fingerprint: the dataset's identity string.
    keep: how many checkpoints to keep (the newest steps, always including this one);
    None keeps all. Returns the checkpoint directory.
    """
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    if not isinstance(step, (int, np.integer)) or step < 0:
        raise CheckpointError(f"checkpoint step: expected an int >= 0, got {step!r}")
    step = int(step)
    arrays, keys, listing = _host_arrays(trees)
    meta = {"format": FORMAT, "version": VERSION, "step": step, "trees": listing, "prng_keys": keys,
            "config": dict(config or {}), "norm_stats": dict(norm_stats or {}),
            "fingerprint": str(fingerprint),
            "saved_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    try:
        meta_text = json.dumps(meta)
    except TypeError as e:
        raise CheckpointError(f"checkpoint meta: expected JSON-able config/norm_stats, got {e}") from e

    tmp = root / f".tmp-step_{step:09d}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        tensorfile.write_file(tmp / ARRAYS, arrays)
        atomic_write_json(tmp / META, json.loads(meta_text))
        _fsync_dir(tmp)
        final = step_dir(root, step)
        trash = None
        if final.exists():  # re-saving a step: move the old one aside first (rename cannot overwrite a dir)
            trash = root / f".old-{final.name}-{uuid.uuid4().hex[:8]}"
            os.replace(final, trash)
        os.replace(tmp, final)
        _fsync_dir(root)
        atomic_write_text(root / LATEST, final.name + "\n")
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _prune(root, step, keep)
    return final


def _prune(root: Path, current: int, keep: Optional[int]) -> None:
    """Drop all but the newest `keep` steps (always keeping `current`) and dead writers' temp dirs."""
    for p in root.iterdir():
        m = _TMP_RE.match(p.name)
        if (m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1)))) or p.name.startswith(".old-"):
            shutil.rmtree(p, ignore_errors=True)
    if keep is None:
        return
    if keep < 1:
        raise CheckpointError(f"checkpoint keep: expected an int >= 1 or None, got {keep!r}")
    others = [s for s in steps(root) if s != current]
    for s in sorted(others, reverse=True)[keep - 1:]:
        shutil.rmtree(step_dir(root, s), ignore_errors=True)


def steps(directory: PathLike) -> list[int]:
    """Steps of the complete checkpoints under `directory`, ascending."""
    root = Path(directory)
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_RE.match(p.name)
        if m and (p / META).is_file() and (p / ARRAYS).is_file():
            found.append(int(m.group(1)))
    return sorted(found)


def latest(directory: PathLike) -> Optional[int]:
    """The step `latest` points to (if complete), else the highest complete step, else None."""
    root = Path(directory)
    try:
        name = (root / LATEST).read_text().strip()
        m = _STEP_RE.match(name)
        if m and (root / name / META).is_file() and (root / name / ARRAYS).is_file():
            return int(m.group(1))
    except OSError:
        pass
    found = steps(root)
    return found[-1] if found else None


def _describe(shape, dtype) -> str:
    return f"{np.dtype(dtype).name}[{','.join(str(d) for d in shape)}]"


def _expected(tree_name: str, template: Any) -> list[tuple[str, tuple, np.dtype, Optional[str], Any]]:
    """[(full name, stored shape, stored dtype, key impl or None, template leaf)] of a template tree."""
    out = []
    for path, leaf in named_leaves(template):
        name = f"{tree_name}{SEP}{path}" if path else tree_name
        if _is_key(leaf):
            data = jax.eval_shape(jax.random.key_data, leaf)
            impl = str(jax.random.key_impl(leaf)) if isinstance(leaf, jax.Array) else None
            out.append((name, tuple(data.shape), np.dtype(data.dtype), impl or "", leaf))
        else:
            dtype = leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
            out.append((name, tuple(np.shape(leaf)), np.dtype(dtype), None, leaf))
    return out


def config_diff(saved: Mapping, expected: Mapping, prefix: str = "") -> list[str]:
    """'a.b: checkpoint X, expected Y' for every differing leaf of two nested config dicts."""
    out = []
    for k in sorted(set(saved) | set(expected), key=str):
        name = f"{prefix}{k}"
        a, b = saved.get(k, "<absent>"), expected.get(k, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += config_diff(a, b, name + ".")
        elif a != b and not (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and list(a) == list(b)):
            out.append(f"{name}: checkpoint {a!r}, expected {b!r}")
    return out


def _mismatch_report(path: Path, missing, unexpected, wrong, cfg_lines, limit: int = 20) -> str:
    def block(title, items):
        if not items:
            return ""
        more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
        return f"\n  {title} ({len(items)}):\n    " + "\n    ".join(items[:limit]) + more
    return (f"{path}: checkpoint does not fit the expected tree: {len(missing)} missing, "
            f"{len(unexpected)} unexpected, {len(wrong)} with another shape/dtype"
            + block("missing from the checkpoint", missing)
            + block("unexpected in the checkpoint", unexpected)
            + block("shape/dtype (checkpoint vs expected)", wrong)
            + block("config fields that differ", cfg_lines))


def _read_meta(ckpt: Path) -> dict:
    try:
        meta = json.loads((ckpt / META).read_text())
    except OSError as e:
        raise CheckpointError(f"{ckpt / META}: cannot read ({e.strerror})") from e
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{ckpt / META}: expected JSON, got a corrupt file ({e})") from e
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CheckpointError(f"{ckpt / META}: expected format {FORMAT!r} version {VERSION}, "
                              f"got {meta.get('format')!r} version {meta.get('version')!r}")
    return meta


def _nest(names: list[str], arrays: Mapping[str, np.ndarray], tree_name: str) -> Any:
    """Nested dicts from '/'-names (used when no template is given)."""
    if names == [tree_name]:
        return arrays[tree_name]
    out: dict = {}
    for n in names:
        parts = n.split(SEP)[1:]
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = arrays[n]
    return out


def _place(arr: np.ndarray, leaf: Any, impl: Optional[str]) -> Any:
    """A restored leaf: a jax array (on the template leaf's sharding, if it has one), except
    numpy where the template leaf is numpy / a Python scalar, or where jax would narrow a
    64-bit dtype (jax_enable_x64 off): those stay numpy so no bits are lost."""
    if impl:
        x = jax.random.wrap_key_data(arr, impl=impl)
    elif isinstance(leaf, (np.ndarray, np.generic, int, float, bool, complex)):
        return arr
    elif arr.dtype.itemsize == 8 and not jax.config.jax_enable_x64:
        return arr
    else:
        x = jnp.asarray(arr)
    sharding = getattr(leaf, "sharding", None)
    return jax.device_put(x, sharding) if isinstance(sharding, jax.sharding.Sharding) else x


def restore(directory: PathLike, step: Optional[int] = None, like: Optional[Mapping[str, Any]] = None, *,
            config: Optional[Mapping] = None, fingerprint: Optional[str] = None) -> Checkpoint:
    """Load checkpoint `step` (default: latest) from `directory`.

    like: {tree name: template pytree} (arrays or jax.ShapeDtypeStruct, e.g. from
    jax.eval_shape); only these trees are read, into the template's structure and,
    where a template leaf has one, its sharding. Any missing / unexpected leaf or
    shape/dtype difference is a CheckpointError listing them (and, if `config` is
    given, the config fields that differ). Without `like`, every tree comes back as
    nested dicts of arrays. fingerprint: if given, must equal the saved one.
    """
    root = Path(directory)
    if step is None:
        step = latest(root)
        if step is None:
            raise CheckpointError(f"{root}: expected a checkpoint directory with step_* checkpoints, found none")
    ckpt = step_dir(root, step)
    if not ckpt.is_dir():
        raise CheckpointError(f"{ckpt}: no checkpoint for step {step} (have steps {steps(root)})")
    meta = _read_meta(ckpt)
    entries, _, _ = tensorfile.read_header(ckpt / ARRAYS)
    listing: dict[str, list[str]] = meta["trees"]
    keys: dict[str, str] = meta["prng_keys"]
    if fingerprint is not None and fingerprint != meta["fingerprint"]:
        raise CheckpointError(f"{ckpt}: dataset fingerprint: checkpoint {meta['fingerprint']!r}, "
                              f"expected {fingerprint!r} (trained on other data)")

    if like is None:
        arrays, _ = tensorfile.read(ckpt / ARRAYS)
        trees = {}
        for t, names in listing.items():
            placed = {n: _place(arrays[n], None, keys.get(n)) for n in names}
            trees[t] = _nest(names, placed, t) if names else None
    else:
        missing, unexpected, wrong, plans = [], [], [], {}
        for t, template in like.items():
            exp = _expected(t, template)
            stored = set(listing.get(t, []))
            if t not in listing:
                missing.append(f"{t} (whole tree; checkpoint has {sorted(listing)})")
            for name, shape, dtype, impl, _leaf in exp:
                if name not in stored:
                    if t in listing:
                        missing.append(f"{name} {_describe(shape, dtype)}")
                    continue
                e = entries[name]
                if e.shape != shape or e.dtype != dtype or (impl is not None) != (name in keys):
                    kind = lambda k: " (PRNG key)" if k else ""  # noqa: E731
                    wrong.append(f"{name}: {_describe(e.shape, e.dtype)}{kind(name in keys)} vs "
                                 f"{_describe(shape, dtype)}{kind(impl is not None)}")
            unexpected += sorted(f"{n} {_describe(entries[n].shape, entries[n].dtype)}"
                                 for n in stored - {x[0] for x in exp})
            plans[t] = exp
        if missing or unexpected or wrong:
            cfg_lines = config_diff(meta["config"], config) if config is not None else []
            raise CheckpointError(_mismatch_report(ckpt, missing, unexpected, wrong, cfg_lines))
        arrays, _ = tensorfile.read(ckpt / ARRAYS, [x[0] for exp in plans.values() for x in exp])
        trees = {}
        for t, exp in plans.items():
            treedef = jax.tree_util.tree_structure(like[t])
            trees[t] = treedef.unflatten([_place(arrays[name], leaf, keys.get(name))
                                          for name, _, _, _, leaf in exp])
    return Checkpoint(step=int(meta["step"]), trees=trees, config=meta["config"],
                      norm_stats=meta["norm_stats"], fingerprint=meta["fingerprint"], path=ckpt)
