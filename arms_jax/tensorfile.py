"""The safetensors file format, written and read with numpy alone (checkpoints and exports).

Layout (https://github.com/huggingface/safetensors, "Format"):

    [8 bytes]  N, little-endian uint64: length of the header
    [N bytes]  UTF-8 JSON: {name: {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]},
                            "__metadata__": {str: str}}, space-padded so data starts 8-aligned
    [rest]     the tensors' raw little-endian C-order bytes, back to back; offsets are
               relative to the start of this byte buffer and cover it without holes

Tensors are written in name order. Arrays are streamed to the file one at a
time, so writing never holds a second copy of the whole tree in memory.
"""
from __future__ import annotations

import json
import os
import struct
import sys
from pathlib import Path
from typing import BinaryIO, Mapping, Optional, Union

import ml_dtypes
import numpy as np

from arms_jax.plumbing.errors import CheckpointError

PathLike = Union[str, os.PathLike]
MAX_HEADER_BYTES = 100 * 1024 * 1024  # the reference implementation's limit

DTYPE_CODES: dict[np.dtype, str] = {
    np.dtype(np.bool_): "BOOL", np.dtype(np.uint8): "U8", np.dtype(np.int8): "I8",
    np.dtype(np.uint16): "U16", np.dtype(np.int16): "I16", np.dtype(np.float16): "F16",
    np.dtype(ml_dtypes.bfloat16): "BF16", np.dtype(np.uint32): "U32", np.dtype(np.int32): "I32",
    np.dtype(np.float32): "F32", np.dtype(np.uint64): "U64", np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64", np.dtype(ml_dtypes.float8_e4m3fn): "F8_E4M3",
    np.dtype(ml_dtypes.float8_e5m2): "F8_E5M2",
}
CODE_DTYPES: dict[str, np.dtype] = {v: k for k, v in DTYPE_CODES.items()}

if sys.byteorder != "little":  # raw bytes are written as in memory
    raise ImportError("arms_jax.tensorfile: expected a little-endian host")


def dtype_code(dtype: np.dtype, name: str = "tensor") -> str:
    """The safetensors dtype string of a numpy dtype; CheckpointError if it has none."""
    code = DTYPE_CODES.get(np.dtype(dtype))
    if code is None:
        raise CheckpointError(f"{name}: expected a dtype among {sorted(CODE_DTYPES)}, got {np.dtype(dtype)}")
    return code


def _header_bytes(arrays: Mapping[str, np.ndarray], metadata: Optional[Mapping[str, str]]) -> bytes:
    header: dict = {}
    if metadata:
        bad = [k for k, v in metadata.items() if not (isinstance(k, str) and isinstance(v, str))]
        if bad:
            raise CheckpointError(f"__metadata__: expected str -> str entries, got non-strings at {bad}")
        header["__metadata__"] = dict(metadata)
    offset = 0
    for name in sorted(arrays):
        a = arrays[name]
        header[name] = {"dtype": dtype_code(a.dtype, name), "shape": list(a.shape),
                        "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return raw + b" " * (-len(raw) % 8)


def write(f: BinaryIO, arrays: Mapping[str, np.ndarray], metadata: Optional[Mapping[str, str]] = None) -> int:
    """Write `arrays` (name -> numpy array) in safetensors format to the open binary file `f`.

    Returns the number of bytes written.
    """
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    header = _header_bytes(arrays, metadata)
    f.write(struct.pack("<Q", len(header)))
    f.write(header)
    total = 8 + len(header)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        if a.nbytes:
            f.write(a.reshape(-1).view(np.uint8))
        total += a.nbytes
    return total


def write_file(path: PathLike, arrays: Mapping[str, np.ndarray],
               metadata: Optional[Mapping[str, str]] = None) -> Path:
    """`write` to `path` (not atomic by itself: write into a temp location, then rename), fsynced."""
    path = Path(path)
    with open(path, "wb") as f:
        write(f, arrays, metadata)
        f.flush()
        os.fsync(f.fileno())
    return path


class Entry:
    """One tensor's header entry."""
    __slots__ = ("name", "dtype", "shape", "begin", "end")

    def __init__(self, name: str, dtype: np.dtype, shape: tuple, begin: int, end: int):
        self.name, self.dtype, self.shape, self.begin, self.end = name, dtype, shape, begin, end


def read_header(path: PathLike) -> tuple[dict[str, Entry], dict[str, str], int]:
    """(entries by name, metadata, byte offset of the data buffer); validates the whole layout."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise CheckpointError(f"{path}: expected a safetensors file (>= 8 bytes), got {size} bytes")
            (n,) = struct.unpack("<Q", head)
            if n > min(MAX_HEADER_BYTES, size - 8):
                raise CheckpointError(f"{path}: header length {n} exceeds the file ({size} bytes): truncated or not safetensors")
            raw = f.read(n)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror})") from e
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: expected a JSON header, got undecodable bytes ({e})") from e
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: expected a JSON object header, got {type(header).__name__}")
    metadata = header.pop("__metadata__", None) or {}
    entries: dict[str, Entry] = {}
    for name, e in header.items():
        try:
            dtype = CODE_DTYPES[e["dtype"]]
            shape = tuple(int(d) for d in e["shape"])
            begin, end = (int(o) for o in e["data_offsets"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: tensor {name!r}: expected dtype/shape/data_offsets, got {e!r:.120}") from err
        if end - begin != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
            raise CheckpointError(f"{path}: tensor {name!r}: offsets {begin}..{end} do not hold {e['dtype']}{list(shape)}")
        entries[name] = Entry(name, dtype, shape, begin, end)
    pos = 0
    for e in sorted(entries.values(), key=lambda e: (e.begin, e.end)):
        if e.begin != pos:
            raise CheckpointError(f"{path}: tensor {e.name!r} starts at {e.begin}, expected {pos} (hole or overlap)")
        pos = e.end
    data_start = 8 + n
    if size - data_start != pos:
        raise CheckpointError(f"{path}: expected {pos} data bytes after the header, got {size - data_start} (truncated?)")
    return entries, metadata, data_start


def read(path: PathLike, names: Optional[list[str]] = None) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(arrays by name, metadata); only `names` when given (CheckpointError if one is absent)."""
    entries, metadata, start = read_header(path)
    if names is None:
        names = sorted(entries)
    absent = [n for n in names if n not in entries]
    if absent:
        raise CheckpointError(f"{path}: expected tensors {absent[:10]} (of {len(absent)} absent), not in the file")
    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f:
        for name in names:
            e = entries[name]
            a = np.empty(e.shape, e.dtype)
            if a.nbytes:
                f.seek(start + e.begin)
                got = f.readinto(a.reshape(-1).view(np.uint8))
                if got != a.nbytes:
                    raise CheckpointError(f"{path}: tensor {name!r}: expected {a.nbytes} bytes, read {got}")
            out[name] = a
    return out, metadata
