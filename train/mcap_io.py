"""One staged stream <-> one MCAP file (zstd), readable by any MCAP tool and by Foxglove.

Layout of a stream file (all messages JSON with a `jsonschema` schema; log time =
tick * dt in nanoseconds):

| topic | schema | per tick |
|---|---|---|
| `/camera/head/compressed` | `foxglove.CompressedImage` (JPEG, base64) | yes |
| `/camera/head/depth` | `foxglove.RawImage` (`32FC1`, metres; only if depth) | yes |
| `/camera/head/segmentation` | `foxglove.CompressedImage` (PNG of code + SEG_OFFSET; only if seg) | yes |
| `/joint_states` | `foxglove.JointStates` (14 ALOHA joints, proprio) | yes |
| `/action` | `arms.Action` (14 floats) | yes |
| `/labels/<name>` | `arms.Label.<name>` (value with fixed shape/dtype) | yes |
| `/instructions` | `arms.Instruction` | when issued |
| `/events` | `arms.Event` (completed self-actions) | when completed |

Metadata records: `arms.stream` (ids, shapes, code version), `arms.meta` (the whole
`meta` dict as JSON), `arms.config` (the generating config as JSON), `arms.labels`
(dtype and per-tick shape of each label), `arms.summary` (counts and label balance,
so an index can be built without reading messages).

Writes are atomic: the whole file is produced in memory and renamed into place, so
a killed writer never leaves a file that looks complete.
"""
from __future__ import annotations

import base64
import dataclasses
import hashlib
import io
import json
import subprocess
from pathlib import Path
from typing import Any, Optional, Union

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from arms_jax.plumbing.errors import DataError
from arms_jax.plumbing.rundir import atomic_write_bytes

FORMAT = "arms-stream/1"
DT = 0.02  # 50 Hz control
NUM_JOINTS = 14
ALOHA_JOINTS = tuple(
    f"{side}_{j}" for side in ("left", "right")
    for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"))
INSTRUCTION_KINDS = ("foreground", "guard", "recall")
EVENT_KEYS = ("verb", "arm", "obj_id", "obj_class", "tick")
META_KEYS = ("stream_id", "family", "seed", "config", "code_version")
LABEL_DTYPES = ("bool", "int32", "float32")

TOPIC_RGB = "/camera/head/compressed"
TOPIC_DEPTH = "/camera/head/depth"
TOPIC_SEG = "/camera/head/segmentation"
SEG_OFFSET = 16  # seg codes (>= -SEG_OFFSET) are stored as uint8 code + SEG_OFFSET in a lossless PNG
TOPIC_JOINTS = "/joint_states"
TOPIC_ACTION = "/action"
TOPIC_INSTR = "/instructions"
TOPIC_EVENTS = "/events"
LABEL_PREFIX = "/labels/"

PathLike = Union[str, Path]


@dataclasses.dataclass
class StreamRecord:
    """In-memory form of one staged never-reset stream of T ticks at 50 Hz.

    Fields:
      rgb: u8[T, H, W, 3] head camera (RGB order).
      proprio: f32[T, 14] joint state, ALOHA order (left 6 joints, left gripper,
        right 6 joints, right gripper; grippers 0 closed .. 1 open).
      action: f32[T, 14] commanded action at each tick, same order.
      instructions: list of dicts, each with `tick` (int), `kind` (one of
        foreground/guard/recall) and `text` (str); any further JSON-able keys
        (e.g. `guard_id`, `priority`) are kept as they are.
      labels: name -> array with leading axis T (bool, int32 or float32), e.g.
        trigger bool[T, G], primitive i32[T, 2], collision bool[T], min_dist f32[T],
        recall_target i32[T], priority i32[T, G].
      events: list of completed self-actions, dicts with `verb` (str), `arm`
        (int 0 left / 1 right), `obj_id` (int), `obj_class` (int or str), `tick` (int),
        plus optional JSON-able extras.
      meta: dict with at least `stream_id` (str), `family` (str), `seed` (int),
        `config` (JSON-able dict) and `code_version` (str); `split` is optional
        (the dataset index is the authority on splits).
      depth: optional f16[T, H, W] depth in metres.
      seg: optional i16[T, H, W] per-pixel segmentation codes (sim_mjx.camera.seg_codes:
        object slot >= 0, background and fixed parts negative).
    """
    rgb: np.ndarray
    proprio: np.ndarray
    action: np.ndarray
    instructions: list[dict[str, Any]]
    labels: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    meta: dict[str, Any]
    depth: Optional[np.ndarray] = None
    seg: Optional[np.ndarray] = None

    @property
    def ticks(self) -> int:
        return int(self.proprio.shape[0])

    def validate(self, where: str = "stream") -> None:
        """Raise DataError naming the first field that does not have the documented form."""
        T = self.ticks
        _check_array(self.rgb, f"{where}.rgb", np.uint8, (T, None, None, 3))
        _check_array(self.proprio, f"{where}.proprio", np.float32, (T, NUM_JOINTS))
        _check_array(self.action, f"{where}.action", np.float32, (T, NUM_JOINTS))
        if self.depth is not None:
            _check_array(self.depth, f"{where}.depth", np.float16, (T,) + self.rgb.shape[1:3])
        if self.seg is not None:
            _check_array(self.seg, f"{where}.seg", np.int16, (T,) + self.rgb.shape[1:3])
            if self.seg.size and (self.seg.min() < -SEG_OFFSET or self.seg.max() > 255 - SEG_OFFSET):
                raise DataError(f"{where}.seg: expected codes in [{-SEG_OFFSET}, {255 - SEG_OFFSET}], "
                                f"got [{self.seg.min()}, {self.seg.max()}]")
        for key in ("proprio", "action"):
            if not np.all(np.isfinite(getattr(self, key))):
                raise DataError(f"{where}.{key}: expected finite values, got NaN/Inf")
        for name, arr in self.labels.items():
            field = f"{where}.labels[{name!r}]"
            if not name or not all(c.isalnum() or c in "_-" for c in name):
                raise DataError(f"{field}: expected a name of letters, digits, '_' or '-'")
            if not isinstance(arr, np.ndarray) or arr.dtype.name not in LABEL_DTYPES:
                raise DataError(f"{field}: expected a numpy array of {'/'.join(LABEL_DTYPES)}, "
                                f"got {getattr(arr, 'dtype', type(arr))}")
            if arr.ndim < 1 or arr.shape[0] != T:
                raise DataError(f"{field}: expected leading axis of {T} ticks, got shape {arr.shape}")
            if arr.dtype == np.float32 and not np.all(np.isfinite(arr)):
                raise DataError(f"{field}: expected finite values, got NaN/Inf")
        for i, ins in enumerate(self.instructions):
            field = f"{where}.instructions[{i}]"
            if not isinstance(ins, dict) or not {"tick", "kind", "text"} <= set(ins):
                raise DataError(f"{field}: expected a dict with tick, kind, text, got {ins!r}")
            if ins["kind"] not in INSTRUCTION_KINDS:
                raise DataError(f"{field}.kind: expected one of {INSTRUCTION_KINDS}, got {ins['kind']!r}")
            _check_tick(ins["tick"], T, f"{field}.tick")
        for i, ev in enumerate(self.events):
            field = f"{where}.events[{i}]"
            if not isinstance(ev, dict) or not set(EVENT_KEYS) <= set(ev):
                raise DataError(f"{field}: expected a dict with {', '.join(EVENT_KEYS)}, got {ev!r}")
            _check_tick(ev["tick"], T, f"{field}.tick")
            if ev["arm"] not in (0, 1):
                raise DataError(f"{field}.arm: expected 0 (left) or 1 (right), got {ev['arm']!r}")
        missing = [k for k in META_KEYS if k not in self.meta]
        if missing:
            raise DataError(f"{where}.meta: expected keys {', '.join(META_KEYS)}; missing {', '.join(missing)}")
        if not isinstance(self.meta["stream_id"], str) or not _safe_id(self.meta["stream_id"]):
            raise DataError(f"{where}.meta.stream_id: expected a non-empty string of letters, digits, "
                            f"'_', '-' or '.', got {self.meta['stream_id']!r}")


def _safe_id(s: str) -> bool:
    return bool(s) and all(c.isalnum() or c in "_-." for c in s) and not s.startswith(".")


def _check_array(a: Any, field: str, dtype: Any, shape: tuple) -> None:
    if not isinstance(a, np.ndarray):
        raise DataError(f"{field}: expected a numpy array, got {type(a).__name__}")
    if a.dtype != dtype:
        raise DataError(f"{field}: expected dtype {np.dtype(dtype).name}, got {a.dtype.name}")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise DataError(f"{field}: expected shape {want}, got {list(a.shape)}")


def _check_tick(t: Any, T: int, field: str) -> None:
    if not isinstance(t, (int, np.integer)) or isinstance(t, bool) or not 0 <= int(t) < T:
        raise DataError(f"{field}: expected an int tick in [0, {T}), got {t!r}")


def code_version() -> str:
    """Package version plus the git commit of the checkout (if any), for provenance."""
    from importlib import metadata
    try:
        version = metadata.version("arms-jax")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{version}+g{commit}" if commit else version


# ---------------------------------------------------------------- schemas

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}

SCHEMA_COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "data": {"type": "string", "contentEncoding": "base64"},
                   "format": {"type": "string"}}}
SCHEMA_RAW_IMAGE = {
    "title": "foxglove.RawImage", "description": "A raw image", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
                   "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0},
                   "data": {"type": "string", "contentEncoding": "base64"}}}
SCHEMA_JOINT_STATES = {
    "title": "foxglove.JointStates", "description": "The state of a set of joints at a given time",
    "type": "object",
    "properties": {"timestamp": _TIME, "joints": {"type": "array", "items": {
        "title": "foxglove.JointState", "type": "object",
        "properties": {"name": {"type": "string"}, "position": {"type": "number"}}}}}}
SCHEMA_ACTION = {
    "title": "arms.Action", "description": "Commanded dual-arm action, ALOHA order", "type": "object",
    "properties": {"timestamp": _TIME, "tick": {"type": "integer"},
                   "action": {"type": "array", "items": {"type": "number"},
                              "minItems": NUM_JOINTS, "maxItems": NUM_JOINTS}}}
SCHEMA_INSTRUCTION = {
    "title": "arms.Instruction", "description": "A language instruction issued on the stream",
    "type": "object", "required": ["tick", "kind", "text"],
    "properties": {"timestamp": _TIME, "tick": {"type": "integer"},
                   "kind": {"type": "string", "enum": list(INSTRUCTION_KINDS)}, "text": {"type": "string"}}}
SCHEMA_EVENT = {
    "title": "arms.Event", "description": "A completed self-action (for memory supervision)",
    "type": "object", "required": list(EVENT_KEYS),
    "properties": {"timestamp": _TIME, "tick": {"type": "integer"}, "verb": {"type": "string"},
                   "arm": {"type": "integer", "enum": [0, 1]}, "obj_id": {"type": "integer"},
                   "obj_class": {"type": ["integer", "string"]}}}


def _label_schema(name: str, dtype: str, shape: tuple[int, ...]) -> dict:
    leaf: dict[str, Any] = {"bool": {"type": "boolean"}, "int32": {"type": "integer"},
                            "float32": {"type": "number"}}[dtype]
    for n in reversed(shape):
        leaf = {"type": "array", "items": leaf, "minItems": n, "maxItems": n}
    return {"title": f"arms.Label.{name}", "description": f"Per-tick label {name!r} ({dtype}{list(shape)})",
            "type": "object", "properties": {"timestamp": _TIME, "tick": {"type": "integer"}, "value": leaf}}


def _stamp(tick: int) -> dict:
    ns = tick_ns(tick)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def tick_ns(tick: int) -> int:
    """Log time in nanoseconds of a tick (50 Hz, tick 0 at t = 0)."""
    return int(round(tick * DT * 1e9))


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# ---------------------------------------------------------------- label stats

def label_stats(arr: np.ndarray) -> dict[str, Any]:
    """Balance of one label over a stream: fraction true (bool), value counts (small-range
    int) or mean/min/max (float and wide int)."""
    if arr.dtype == np.bool_:
        return {"kind": "bool", "count": int(arr.size), "true": int(arr.sum())}
    if arr.dtype.kind == "i":
        vals, counts = np.unique(arr, return_counts=True)
        if len(vals) <= 32:
            return {"kind": "int", "count": int(arr.size),
                    "values": {str(int(v)): int(c) for v, c in zip(vals, counts)}}
    a = arr.astype(np.float64)
    return {"kind": "float", "count": int(a.size), "sum": float(a.sum()),
            "min": float(a.min()) if a.size else 0.0, "max": float(a.max()) if a.size else 0.0}


def stream_summary(rec: StreamRecord) -> dict[str, Any]:
    """Counts and label balance of a stream (stored in the file so an index needs no decode)."""
    kinds = {k: 0 for k in INSTRUCTION_KINDS}
    for ins in rec.instructions:
        kinds[ins["kind"]] += 1
    verbs: dict[str, int] = {}
    classes: dict[str, int] = {}
    for ev in rec.events:
        verbs[str(ev["verb"])] = verbs.get(str(ev["verb"]), 0) + 1
        classes[str(ev["obj_class"])] = classes.get(str(ev["obj_class"]), 0) + 1
    return {"ticks": rec.ticks, "instructions": kinds, "events": len(rec.events), "event_verbs": verbs,
            "event_classes": classes,
            "labels": {n: label_stats(a) for n, a in rec.labels.items()}}


# ---------------------------------------------------------------- writing

def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of one u8[H, W, 3] RGB frame."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise DataError(f"rgb: JPEG encoding failed for a frame of shape {rgb.shape}")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """u8[H, W, 3] RGB frame from JPEG bytes; DataError if they are not a JPEG image."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError("rgb: a frame is not a decodable JPEG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_seg(seg: np.ndarray) -> bytes:
    """Lossless PNG bytes of one i16[H, W] segmentation frame (stored as code + SEG_OFFSET)."""
    ok, buf = cv2.imencode(".png", (seg.astype(np.int16) + SEG_OFFSET).astype(np.uint8))
    if not ok:
        raise DataError(f"seg: PNG encoding failed for a frame of shape {seg.shape}")
    return buf.tobytes()


def decode_seg(data: bytes) -> np.ndarray:
    """i16[H, W] segmentation codes from PNG bytes; DataError if they are not a PNG image."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise DataError("seg: a frame is not a decodable single-channel PNG image")
    return img.astype(np.int16) - SEG_OFFSET


def encode_stream(rec: StreamRecord, *, jpeg_quality: int = 90) -> bytes:
    """The MCAP bytes of `rec` (validated first). See the module docstring for the layout."""
    rec.validate()
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start(profile="", library=f"arms-jax {FORMAT}")

    def channel(topic: str, schema: dict, metadata: Optional[dict[str, str]] = None) -> int:
        sid = w.register_schema(schema["title"], "jsonschema", _dumps(schema))
        return w.register_channel(topic, "json", sid, metadata or {})

    T, H, W = rec.ticks, rec.rgb.shape[1], rec.rgb.shape[2]
    ch_rgb = channel(TOPIC_RGB, SCHEMA_COMPRESSED_IMAGE)
    ch_depth = channel(TOPIC_DEPTH, SCHEMA_RAW_IMAGE) if rec.depth is not None else None
    ch_seg = channel(TOPIC_SEG, SCHEMA_COMPRESSED_IMAGE) if rec.seg is not None else None
    ch_joint = channel(TOPIC_JOINTS, SCHEMA_JOINT_STATES)
    ch_act = channel(TOPIC_ACTION, SCHEMA_ACTION)
    ch_instr = channel(TOPIC_INSTR, SCHEMA_INSTRUCTION)
    ch_ev = channel(TOPIC_EVENTS, SCHEMA_EVENT)
    label_specs = {n: {"dtype": a.dtype.name, "shape": list(a.shape[1:])} for n, a in rec.labels.items()}
    ch_labels = {n: channel(LABEL_PREFIX + n, _label_schema(n, s["dtype"], tuple(s["shape"])),
                            {"dtype": s["dtype"], "shape": json.dumps(s["shape"])})
                 for n, s in label_specs.items()}
    instr_at: dict[int, list[dict]] = {}
    for ins in rec.instructions:
        instr_at.setdefault(int(ins["tick"]), []).append(ins)
    events_at: dict[int, list[dict]] = {}
    for ev in rec.events:
        events_at.setdefault(int(ev["tick"]), []).append(ev)

    def put(ch: int, t: int, msg: dict) -> None:
        ns = tick_ns(t)
        w.add_message(ch, log_time=ns, data=_dumps(msg), publish_time=ns)

    proprio, action = rec.proprio.tolist(), rec.action.tolist()
    labels = {n: a.tolist() for n, a in rec.labels.items()}
    for t in range(T):
        ts = _stamp(t)
        put(ch_rgb, t, {"timestamp": ts, "frame_id": "head_camera", "format": "jpeg",
                        "data": base64.b64encode(encode_jpeg(rec.rgb[t], jpeg_quality)).decode()})
        if ch_depth is not None:
            d = np.ascontiguousarray(rec.depth[t], dtype="<f4")
            put(ch_depth, t, {"timestamp": ts, "frame_id": "head_camera", "width": W, "height": H,
                              "encoding": "32FC1", "step": 4 * W,
                              "data": base64.b64encode(d.tobytes()).decode()})
        if ch_seg is not None:
            put(ch_seg, t, {"timestamp": ts, "frame_id": "head_camera", "format": "png",
                            "data": base64.b64encode(encode_seg(rec.seg[t])).decode()})
        put(ch_joint, t, {"timestamp": ts, "joints": [{"name": n, "position": p}
                                                      for n, p in zip(ALOHA_JOINTS, proprio[t])]})
        put(ch_act, t, {"timestamp": ts, "tick": t, "action": action[t]})
        for ins in instr_at.get(t, ()):
            put(ch_instr, t, {**_jsonable(ins, "instructions"), "timestamp": ts, "tick": t})
        for ev in events_at.get(t, ()):
            put(ch_ev, t, {**_jsonable(ev, "events"), "timestamp": ts, "tick": t})
        for n, ch in ch_labels.items():
            put(ch, t, {"timestamp": ts, "tick": t, "value": labels[n][t]})

    meta = _jsonable(rec.meta, "meta")
    w.add_metadata("arms.stream", {
        "format": FORMAT, "stream_id": str(meta["stream_id"]), "family": str(meta["family"]),
        "seed": str(meta["seed"]), "split": str(meta.get("split", "")),
        "code_version": str(meta["code_version"]), "ticks": str(T), "height": str(H), "width": str(W),
        "has_depth": str(rec.depth is not None).lower(), "has_seg": str(rec.seg is not None).lower(),
        "dt": repr(DT),
        "instructions": str(len(rec.instructions)), "events": str(len(rec.events))})
    w.add_metadata("arms.meta", {"json": json.dumps(meta, sort_keys=True)})
    w.add_metadata("arms.config", {"json": json.dumps(meta["config"], sort_keys=True)})
    w.add_metadata("arms.labels", {n: json.dumps(s) for n, s in label_specs.items()})
    w.add_metadata("arms.summary", {"json": json.dumps(stream_summary(rec), sort_keys=True)})
    w.finish()
    return buf.getvalue()


def _jsonable(obj: Any, field: str) -> Any:
    """A JSON round trip of `obj` (numpy scalars become Python ones); DataError if impossible."""
    def default(x: Any) -> Any:
        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
        raise TypeError(type(x).__name__)
    try:
        return json.loads(json.dumps(obj, default=default, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise DataError(f"{field}: expected JSON-able values, got {e}") from None


def write_stream(path: PathLike, rec: StreamRecord, *, jpeg_quality: int = 90) -> dict[str, Any]:
    """Write `rec` to `path` atomically. Returns {"path", "bytes", "sha256"} of the file."""
    data = encode_stream(rec, jpeg_quality=jpeg_quality)
    atomic_write_bytes(path, data)
    return {"path": str(path), "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


# ---------------------------------------------------------------- reading

@dataclasses.dataclass
class Shard:
    """A stream file as read for training: everything decoded except the JPEG frames.

    `jpeg` holds the T compressed head-camera frames (decode with `decode_jpeg`);
    `header` is the `arms.stream` metadata (strings), `label_specs` the dtype and
    per-tick shape of each label; other fields are as in `StreamRecord`.
    """
    path: str
    header: dict[str, str]
    meta: dict[str, Any]
    label_specs: dict[str, dict[str, Any]]
    summary: dict[str, Any]
    jpeg: list[bytes]
    proprio: np.ndarray
    action: np.ndarray
    labels: dict[str, np.ndarray]
    instructions: list[dict[str, Any]]
    events: list[dict[str, Any]]
    depth: Optional[np.ndarray] = None
    seg: Optional[np.ndarray] = None

    @property
    def ticks(self) -> int:
        return int(self.proprio.shape[0])

    def to_record(self) -> StreamRecord:
        """Decode every frame and return the full `StreamRecord`."""
        rgb = np.stack([decode_jpeg(b) for b in self.jpeg]) if self.jpeg else np.zeros((0, 0, 0, 3), np.uint8)
        return StreamRecord(rgb=rgb, proprio=self.proprio, action=self.action,
                            instructions=self.instructions, labels=self.labels, events=self.events,
                            meta=self.meta, depth=self.depth, seg=self.seg)


def read_metadata(path: PathLike) -> dict[str, dict[str, str]]:
    """The metadata records of a stream file (name -> dict), read through the summary section only."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            out = {m.name: dict(m.metadata) for m in make_reader(f, validate_crcs=True).iter_metadata()}
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except Exception as e:  # the mcap reader raises many types on damaged input
        raise DataError(f"{path}: not a complete MCAP file ({type(e).__name__}: {e})") from None
    if out.get("arms.stream", {}).get("format") != FORMAT:
        raise DataError(f"{path}: expected an '{FORMAT}' stream file (metadata arms.stream.format), "
                        f"got {out.get('arms.stream', {}).get('format')!r}")
    return out


def read_shard(path: PathLike) -> Shard:
    """Read and check a whole stream file; JPEG frames stay compressed.

    Raises DataError naming the file and what is wrong: not MCAP / truncated, CRC
    mismatch, a message that is not valid JSON, a per-tick topic with missing or
    out-of-order ticks, or a label whose values do not have the declared shape.
    """
    path = Path(path)
    md = read_metadata(path)
    header = md["arms.stream"]
    try:
        T = int(header["ticks"])
        meta = json.loads(md["arms.meta"]["json"])
        summary = json.loads(md["arms.summary"]["json"])
        specs = {n: json.loads(s) for n, s in md.get("arms.labels", {}).items()}
    except (KeyError, ValueError) as e:
        raise DataError(f"{path}: metadata is incomplete or not JSON ({type(e).__name__}: {e})") from None
    has_depth = header.get("has_depth") == "true"
    has_seg = header.get("has_seg") == "true"
    per_tick = {TOPIC_RGB: [], TOPIC_JOINTS: [], TOPIC_ACTION: []}
    if has_depth:
        per_tick[TOPIC_DEPTH] = []
    if has_seg:
        per_tick[TOPIC_SEG] = []
    for n in specs:
        per_tick[LABEL_PREFIX + n] = []
    instructions: list[dict] = []
    events: list[dict] = []
    try:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
                msg = json.loads(message.data)
                if channel.topic in per_tick:
                    per_tick[channel.topic].append(msg)
                elif channel.topic == TOPIC_INSTR:
                    msg.pop("timestamp", None)
                    instructions.append(msg)
                elif channel.topic == TOPIC_EVENTS:
                    msg.pop("timestamp", None)
                    events.append(msg)
    except DataError:
        raise
    except Exception as e:
        raise DataError(f"{path}: damaged MCAP data ({type(e).__name__}: {e})") from None
    for topic, msgs in per_tick.items():
        if len(msgs) != T:
            raise DataError(f"{path}: topic {topic} has {len(msgs)} messages, expected {T} (one per tick)")
    try:
        for topic in (TOPIC_ACTION, *(LABEL_PREFIX + n for n in specs)):
            if [m["tick"] for m in per_tick[topic]] != list(range(T)):
                raise DataError(f"{path}: topic {topic} does not hold ticks 0..{T - 1} in order")
        jpeg = [base64.b64decode(m["data"], validate=True) for m in per_tick[TOPIC_RGB]]
        proprio = np.array([[j["position"] for j in m["joints"]] for m in per_tick[TOPIC_JOINTS]],
                           np.float32).reshape(T, NUM_JOINTS)
        action = np.array([m["action"] for m in per_tick[TOPIC_ACTION]], np.float32).reshape(T, NUM_JOINTS)
        labels = {}
        for n, s in specs.items():
            arr = np.array([m["value"] for m in per_tick[LABEL_PREFIX + n]], dtype=s["dtype"])
            if arr.shape != (T, *s["shape"]):
                raise DataError(f"{path}: label {n!r} has shape {list(arr.shape)}, "
                                f"expected {[T, *s['shape']]}")
            labels[n] = arr
        depth = None
        if has_depth:
            H, W = int(header["height"]), int(header["width"])
            depth = np.stack([np.frombuffer(base64.b64decode(m["data"]), "<f4").reshape(H, W)
                              for m in per_tick[TOPIC_DEPTH]]).astype(np.float16)
        seg = None
        if has_seg:
            seg = np.stack([decode_seg(base64.b64decode(m["data"], validate=True)) for m in per_tick[TOPIC_SEG]])
    except DataError:
        raise
    except (KeyError, ValueError, TypeError) as e:
        raise DataError(f"{path}: malformed message ({type(e).__name__}: {e})") from None
    return Shard(path=str(path), header=header, meta=meta, label_specs=specs, summary=summary, jpeg=jpeg,
                 proprio=proprio, action=action, labels=labels, instructions=instructions, events=events,
                 depth=depth, seg=seg)


def read_stream(path: PathLike) -> StreamRecord:
    """Read a stream file back into a `StreamRecord` (frames JPEG-decoded)."""
    return read_shard(path).to_record()


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

