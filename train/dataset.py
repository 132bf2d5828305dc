"""The ARMS dataset on disk: a folder of stream files plus `index.json`.

Layout::

    DIR/index.json            streams, ticks, families, split, sha256 per file, fingerprint
    DIR/streams/<id>.mcap     one MCAP file per stream (train.mcap_io)

The split is 90/10 train/val by whole stream (paper §3.7), decided by a seeded hash
of the stream id, so it does not depend on file order and a given stream keeps its
split when others are added at the same seed and size. The fingerprint is a hash of
the index entries that define the data (ids, checksums, splits, ticks); checkpoints
store it to say which data they were trained on.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable, Optional, Union

from arms_jax.plumbing.errors import DataError
from arms_jax.plumbing.rundir import atomic_write_json
from train import mcap_io

INDEX_NAME = "index.json"
STREAMS_DIR = "streams"
INDEX_FORMAT = "arms-dataset/1"
SKILL_PREFIX = "skill:"    # family of a skill demo's shard: SKILL_PREFIX + skill name
PathLike = Union[str, Path]


def shard_path(dataset_dir: PathLike, stream_id: str) -> Path:
    """Where the file of `stream_id` lives inside a dataset folder."""
    return Path(dataset_dir) / STREAMS_DIR / f"{stream_id}.mcap"


# ---------------------------------------------------------------- split

def _unit_hash(seed: int, stream_id: str) -> float:
    h = hashlib.sha256(f"{seed}:{stream_id}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0 ** 64


def assign_splits(stream_ids: Iterable[str], *, seed: int = 0, val_fraction: float = 0.1) -> dict[str, str]:
    """stream id -> "train" | "val": the round(N * val_fraction) ids with the smallest seeded
    hash go to validation (at least one when N >= 2 and val_fraction > 0)."""
    ids = sorted(set(stream_ids))
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(f"data.val_fraction: expected a float in [0, 1), got {val_fraction!r}")
    n_val = int(round(len(ids) * val_fraction))
    if val_fraction > 0 and len(ids) >= 2:
        n_val = max(1, n_val)
    ranked = sorted(ids, key=lambda s: (_unit_hash(seed, s), s))
    val = set(ranked[:n_val])
    return {s: ("val" if s in val else "train") for s in ids}


# ---------------------------------------------------------------- index

def shard_kind(family: str) -> str:
    """'skill' for a skill demo's shard (family `skill:<name>`), else 'stream'."""
    return "skill" if str(family).startswith(SKILL_PREFIX) else "stream"


def _entry(dataset_dir: Path, path: Path) -> dict[str, Any]:
    md = mcap_io.read_metadata(path)
    hdr = md["arms.stream"]
    try:
        summary = json.loads(md["arms.summary"]["json"])
        labels = {n: json.loads(s) for n, s in md.get("arms.labels", {}).items()}
    except (KeyError, ValueError) as e:
        raise DataError(f"{path}: metadata is incomplete or not JSON ({e})") from None
    if path.stem != hdr["stream_id"]:
        raise DataError(f"{path}: file name must be the stream id {hdr['stream_id']!r}.mcap")
    return {"id": hdr["stream_id"], "file": path.relative_to(dataset_dir).as_posix(),
            "ticks": int(hdr["ticks"]), "family": hdr["family"], "kind": shard_kind(hdr["family"]),
            "seed": int(hdr["seed"]),
            "height": int(hdr["height"]), "width": int(hdr["width"]), "has_depth": hdr["has_depth"] == "true",
            "has_seg": hdr.get("has_seg") == "true",
            "code_version": hdr["code_version"], "bytes": path.stat().st_size,
            "sha256": mcap_io.file_sha256(path), "labels": labels, "summary": summary}


def fingerprint(index: dict[str, Any]) -> str:
    """Hex SHA-256 (first 16 digits) over what defines the data: format, split seed and,
    per stream, id, split, ticks and file checksum."""
    core = {"format": index.get("format"), "split_seed": index.get("split_seed"),
            "streams": [[s["id"], s["split"], s["ticks"], s["sha256"]]
                        for s in sorted(index["streams"], key=lambda s: s["id"])]}
    return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()[:16]


def build_index(dataset_dir: PathLike, *, seed: int = 0, val_fraction: float = 0.1,
                write: bool = True) -> dict[str, Any]:
    """Scan `DIR/streams/*.mcap` (metadata only, plus a checksum pass) and return the index;
    also write `DIR/index.json` atomically when `write`. A file that cannot be indexed
    raises DataError naming it (run `validate` for a full report)."""
    d = Path(dataset_dir)
    files = sorted((d / STREAMS_DIR).glob("*.mcap"))
    entries = [_entry(d, p) for p in files]
    ids = [e["id"] for e in entries]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise DataError(f"{d / STREAMS_DIR}: duplicate stream ids {sorted(dup)}")
    splits = assign_splits(ids, seed=seed, val_fraction=val_fraction)
    for e in entries:
        e["split"] = splits[e["id"]]
    index = {"format": INDEX_FORMAT, "split_seed": int(seed), "val_fraction": float(val_fraction),
             "streams": entries,
             "totals": {"streams": len(entries), "ticks": sum(e["ticks"] for e in entries),
                        "train": sum(e["split"] == "train" for e in entries),
                        "val": sum(e["split"] == "val" for e in entries)}}
    index["fingerprint"] = fingerprint(index)
    if write:
        atomic_write_json(d / INDEX_NAME, index)
    return index


def load_index(dataset_dir: PathLike) -> dict[str, Any]:
    """Read and check `DIR/index.json`; DataError naming the file if missing or malformed."""
    p = Path(dataset_dir) / INDEX_NAME
    try:
        index = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{p}: dataset index not found (build the dataset, or run build_index)") from None
    except ValueError as e:
        raise DataError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT or \
            not isinstance(index.get("streams"), list):
        raise DataError(f"{p}: expected an '{INDEX_FORMAT}' index with a 'streams' list")
    for i, s in enumerate(index["streams"]):
        missing = [k for k in ("id", "file", "ticks", "family", "split", "sha256") if k not in s]
        if missing:
            raise DataError(f"{p}: streams[{i}] lacks {', '.join(missing)}")
    if index.get("fingerprint") != fingerprint(index):
        raise DataError(f"{p}: fingerprint {index.get('fingerprint')!r} does not match its entries "
                        f"({fingerprint(index)!r}); the index was edited by hand or is damaged")
    return index


def select(index: dict[str, Any], split: Optional[str]) -> list[dict[str, Any]]:
    """Index entries of one split ("train" / "val"), or all of them for None, sorted by id."""
    if split not in (None, "train", "val"):
        raise DataError(f"split: expected 'train', 'val' or None, got {split!r}")
    return sorted((s for s in index["streams"] if split is None or s["split"] == split), key=lambda s: s["id"])


# ---------------------------------------------------------------- validate

@dataclasses.dataclass
class Problem:
    """One thing wrong with one file."""
    file: str
    reason: str


@dataclasses.dataclass
class ValidationReport:
    """What `validate` found: `problems` (file, reason) and notes that do not make it fail."""
    dataset_dir: str
    checked: int = 0
    problems: list[Problem] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def bad_files(self) -> set[str]:
        return {p.file for p in self.problems}

    def format(self) -> str:
        lines = [f"{self.dataset_dir}: {self.checked} stream files checked, "
                 f"{len(self.problems)} problem(s)" + ("" if self.problems else " - OK")]
        lines += [f"  BAD  {p.file}: {p.reason}" for p in self.problems]
        lines += [f"  note {n}" for n in self.notes]
        return "\n".join(lines)


def check_shard(path: PathLike, entry: Optional[dict[str, Any]] = None, *, decode_frames: bool = False) -> None:
    """Raise DataError if one stream file is missing, truncated, corrupt or disagrees with its
    index `entry` (size, sha256, ticks, stream id). `decode_frames` also JPEG-decodes every frame."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: file listed in the index is missing")
    if entry is not None:
        size = path.stat().st_size
        if "bytes" in entry and size != entry["bytes"]:
            raise DataError(f"{path}: size {size} bytes, index says {entry['bytes']} (truncated or rewritten)")
        digest = mcap_io.file_sha256(path)
        if digest != entry["sha256"]:
            raise DataError(f"{path}: sha256 {digest[:12]}... does not match the index ({entry['sha256'][:12]}...)")
    shard = mcap_io.read_shard(path)
    if entry is not None:
        if shard.ticks != entry["ticks"]:
            raise DataError(f"{path}: {shard.ticks} ticks, index says {entry['ticks']}")
        if shard.header["stream_id"] != entry["id"]:
            raise DataError(f"{path}: stream id {shard.header['stream_id']!r}, index says {entry['id']!r}")
    if decode_frames:
        for t, b in enumerate(shard.jpeg):
            try:
                mcap_io.decode_jpeg(b)
            except DataError:
                raise DataError(f"{path}: frame at tick {t} is not a decodable JPEG") from None


def validate(dataset_dir: PathLike, *, decode_frames: bool = False) -> ValidationReport:
    """Check the index and every stream file; never raises for bad data, reports it.

    Finds: a missing or malformed index, files listed but missing, truncated files,
    flipped bytes (sha256 / CRC / JSON / MCAP structure), tick counts that disagree,
    stream files on disk that the index does not list, and leftover temp files of
    interrupted writes (as notes: they are never read as shards).
    """
    d = Path(dataset_dir)
    rep = ValidationReport(str(d))
    try:
        index = load_index(d)
    except DataError as e:
        rep.problems.append(Problem(str(d / INDEX_NAME), str(e).split(": ", 1)[-1]))
        return rep
    listed = set()
    for entry in index["streams"]:
        path = d / entry["file"]
        listed.add(path.resolve())
        rep.checked += 1
        try:
            check_shard(path, entry, decode_frames=decode_frames)
        except DataError as e:
            msg = str(e)
            rep.problems.append(Problem(str(path), msg[len(str(path)) + 2:] if msg.startswith(str(path)) else msg))
    for p in sorted((d / STREAMS_DIR).glob("*.mcap")):
        if p.resolve() not in listed:
            rep.problems.append(Problem(str(p), "stream file is not listed in the index (rebuild the index)"))
    for p in sorted((d / STREAMS_DIR).glob(".*.tmp")):
        rep.notes.append(f"{p}: temp file of an interrupted write (safe to delete)")
    return rep


# ---------------------------------------------------------------- inspect

def inspect(dataset_dir: PathLike) -> dict[str, Any]:
    """Summary of a dataset from its index: streams and ticks per split, per family the
    streams, ticks, instructions by kind and events; per label its balance."""
    index = load_index(dataset_dir)
    fams: dict[str, dict[str, Any]] = {}
    labels: dict[str, dict[str, Any]] = {}
    for s in index["streams"]:
        f = fams.setdefault(s["family"], {"streams": 0, "train": 0, "val": 0, "ticks": 0, "events": 0,
                                          "foreground": 0, "guard": 0, "recall": 0})
        f["streams"] += 1
        f[s["split"]] += 1
        f["ticks"] += s["ticks"]
        f["events"] += s["summary"].get("events", 0)
        for k, n in s["summary"].get("instructions", {}).items():
            f[k] = f.get(k, 0) + n
        for name, st in s["summary"].get("labels", {}).items():
            acc = labels.setdefault(name, {"kind": st["kind"], "count": 0, "true": 0, "values": {},
                                           "sum": 0.0, "min": float("inf"), "max": float("-inf")})
            acc["count"] += st["count"]
            if st["kind"] == "bool":
                acc["true"] += st["true"]
            elif st["kind"] == "int":
                for v, c in st["values"].items():
                    acc["values"][v] = acc["values"].get(v, 0) + c
            else:
                acc["sum"] += st["sum"]
                acc["min"], acc["max"] = min(acc["min"], st["min"]), max(acc["max"], st["max"])
    balance = {}
    for name, acc in sorted(labels.items()):
        if acc["kind"] == "bool":
            balance[name] = {"kind": "bool", "positive_fraction": acc["true"] / max(acc["count"], 1)}
        elif acc["kind"] == "int":
            balance[name] = {"kind": "int", "fractions": {v: c / max(acc["count"], 1) for v, c in
                                                          sorted(acc["values"].items(), key=lambda kv: int(kv[0]))}}
        else:
            balance[name] = {"kind": "float", "mean": acc["sum"] / max(acc["count"], 1),
                             "min": acc["min"], "max": acc["max"]}
    return {"dataset_dir": str(dataset_dir), "fingerprint": index["fingerprint"], "totals": index["totals"],
            "families": dict(sorted(fams.items())), "labels": balance}


def format_inspect(info: dict[str, Any]) -> str:
    """`inspect`'s result as text tables (families, then label balance)."""
    t = info["totals"]
    out = [f"{info['dataset_dir']}  fingerprint {info['fingerprint']}",
           f"{t['streams']} streams ({t['train']} train / {t['val']} val), {t['ticks']} ticks "
           f"({t['ticks'] * mcap_io.DT / 60:.1f} min at 50 Hz)", "",
           "| family | streams | train | val | ticks | foreground | guard | recall | events |",
           "|---|---|---|---|---|---|---|---|---|"]
    for name, f in info["families"].items():
        out.append(f"| {name} | {f['streams']} | {f['train']} | {f['val']} | {f['ticks']} | {f['foreground']} "
                   f"| {f['guard']} | {f['recall']} | {f['events']} |")
    out += ["", "| label | balance |", "|---|---|"]
    for name, b in info["labels"].items():
        if b["kind"] == "bool":
            text = f"{100 * b['positive_fraction']:.2f}% true"
        elif b["kind"] == "int":
            text = ", ".join(f"{v}: {100 * p:.1f}%" for v, p in b["fractions"].items())
        else:
            text = f"mean {b['mean']:.4g} (min {b['min']:.4g}, max {b['max']:.4g})"
        out.append(f"| {name} | {text} |")
    return "\n".join(out) + "\n"


def write_dataset(dataset_dir: PathLike, records: Iterable[mcap_io.StreamRecord], *, seed: int = 0,
                  val_fraction: float = 0.1, jpeg_quality: int = 90) -> dict[str, Any]:
    """Write each record to `DIR/streams/<stream_id>.mcap` (atomically) and build the index."""
    d = Path(dataset_dir)
    os.makedirs(d / STREAMS_DIR, exist_ok=True)
    for rec in records:
        mcap_io.write_stream(shard_path(d, str(rec.meta["stream_id"])), rec, jpeg_quality=jpeg_quality)
    return build_index(d, seed=seed, val_fraction=val_fraction)
