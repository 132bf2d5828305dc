"""Byte-level UTF-8 tokenizer with special tokens (no vocabulary file, no download).

Ids 0..NUM_SPECIAL-1 are special tokens, then the 256 byte values:

    id = BYTE_OFFSET + byte          (BYTE_OFFSET = NUM_SPECIAL = 16)
    VOCAB_SIZE = NUM_SPECIAL + 256 = 272

Specials: PAD=0 (always masked out), BOS, EOS, SEP and one *segment marker* per
context module (<gate>, <state>, <memory>, <instr>, <guard>, <recall>,
<image>); the rest are reserved. A segment's text starts with its marker, so
the backbone can tell the modules' sentences apart even without segment ids.

Strings are host data, so encoding runs in NumPy on the host; the arrays it
produces (`ids int32[L]`, `mask bool[L]`) are what jitted code consumes. The
in-jit sentence builders (`arms_jax.sentences`) assemble pre-tokenized
fragments made with `encode_fragment`.
"""
from __future__ import annotations

import warnings
from typing import Iterable, Sequence

import numpy as np

NUM_SPECIAL = 16
BYTE_OFFSET = NUM_SPECIAL
VOCAB_SIZE = NUM_SPECIAL + 256

SPECIAL_NAMES: tuple[str, ...] = (
    "<pad>", "<bos>", "<eos>", "<sep>",
    "<gate>", "<state>", "<memory>", "<instr>", "<guard>", "<recall>", "<image>",
)
SPECIALS: dict[str, int] = {name: i for i, name in enumerate(SPECIAL_NAMES)}
PAD, BOS, EOS, SEP = 0, 1, 2, 3
GATE, STATE, MEMORY, INSTR, GUARD, RECALL, IMAGE = (SPECIALS[n] for n in (
    "<gate>", "<state>", "<memory>", "<instr>", "<guard>", "<recall>", "<image>"))
assert len(SPECIAL_NAMES) <= NUM_SPECIAL


def special(name: str) -> int:
    """Id of the special token `name` (e.g. "<memory>"); ValueError naming the choices otherwise."""
    if name not in SPECIALS:
        raise ValueError(f"tokenizer special: expected one of {', '.join(SPECIAL_NAMES)}, got {name!r}")
    return SPECIALS[name]


def _prefix_ids(prefix: Sequence[str | int]) -> list[int]:
    return [p if isinstance(p, int) else special(p) for p in prefix]


class InstructionCutWarning(UserWarning):
    """An instruction longer than its token slot was cut: the words at its end (often the
    destination and the urgency) never reach the model."""


_CUT_WARNED: set = set()


def warn_if_cut(text: str, max_len: int, reserved: int, field: str) -> bool:
    """Whether `text` loses bytes in a slot of `max_len` tokens of which `reserved` are specials
    (BOS, kind tag, EOS); the first such cut per (field, max_len) in a process warns, naming the
    config field and the length that keeps that instruction whole."""
    n = len(text.encode("utf-8"))
    cut = n > max_len - reserved
    if cut and (field, max_len) not in _CUT_WARNED:
        _CUT_WARNED.add((field, max_len))
        warnings.warn(f"{field}={max_len}: an instruction of {n} bytes is cut to {max_len - reserved} "
                      f"({text!r}); {field} >= {n + reserved} keeps this one whole (cuts of other lengths "
                      f"are not reported again)", InstructionCutWarning,
                      stacklevel=3)
    return cut


def _utf8_prefix(data: bytes, limit: int) -> bytes:
    """The longest prefix of `data` of at most `limit` bytes that ends on a character boundary."""
    if len(data) <= limit:
        return data
    cut = limit
    while cut > 0 and (data[cut] & 0xC0) == 0x80:  # data[cut] continues a character: back off
        cut -= 1
    return data[:cut]


def encode_fragment(text: str, prefix: Sequence[str | int] = ()) -> np.ndarray:
    """int32[n] ids of `prefix` specials followed by the bytes of `text` (no BOS/EOS, no padding)."""
    body = np.frombuffer(text.encode("utf-8"), np.uint8).astype(np.int32) + BYTE_OFFSET
    return np.concatenate([np.array(_prefix_ids(prefix), np.int32), body])


def encode(text: str, max_len: int, *, bos: bool = True, eos: bool = True,
           prefix: Sequence[str | int] = (), truncate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Encode `text` to (ids int32[max_len], mask bool[max_len]), right-padded with PAD.

    Layout: [BOS] prefix-specials utf8-bytes [EOS] PAD... ; mask is True on every
    non-pad position. Too long a text is cut at a character boundary (EOS kept)
    when `truncate`, else ValueError.
    """
    if not isinstance(text, str):
        raise TypeError(f"tokenizer.encode: expected a str, got {type(text).__name__}")
    if max_len < 1:
        raise ValueError(f"tokenizer.encode max_len: expected an int >= 1, got {max_len!r}")
    head = ([BOS] if bos else []) + _prefix_ids(prefix)
    tail = [EOS] if eos else []
    room = max_len - len(head) - len(tail)
    if room < 0:
        raise ValueError(f"tokenizer.encode max_len: expected >= {len(head) + len(tail)} "
                         f"(BOS/prefix/EOS), got {max_len}")
    data = text.encode("utf-8")
    if len(data) > room and not truncate:
        raise ValueError(f"tokenizer.encode: text of {len(data)} bytes does not fit max_len={max_len} "
                         f"({room} bytes of room): {text[:40]!r}")
    data = _utf8_prefix(data, room)
    ids = np.full((max_len,), PAD, np.int32)
    seq = head + [b + BYTE_OFFSET for b in data] + tail
    ids[:len(seq)] = seq
    return ids, ids != PAD


def decode(ids: Iterable[int] | np.ndarray, *, skip_special: bool = False) -> str:
    """Text of `ids`: PAD dropped, bytes decoded as UTF-8 (invalid sequences replaced).

    Other specials are rendered as their names ("<memory>") unless `skip_special`.
    Accepts NumPy or JAX arrays of any integer dtype (1-D).
    """
    arr = np.asarray(ids).astype(np.int64).reshape(-1)
    if arr.size and (arr.min() < 0 or arr.max() >= VOCAB_SIZE):
        bad = arr[(arr < 0) | (arr >= VOCAB_SIZE)][0]
        raise ValueError(f"tokenizer.decode: expected ids in [0, {VOCAB_SIZE}), got {int(bad)}")
    out: list[str] = []
    run = bytearray()
    for i in arr.tolist():
        if i >= BYTE_OFFSET:
            run.append(i - BYTE_OFFSET)
            continue
        if run:
            out.append(run.decode("utf-8", errors="replace"))
            run = bytearray()
        if i != PAD and not skip_special:
            out.append(SPECIAL_NAMES[i] if i < len(SPECIAL_NAMES) else f"<reserved{i}>")
    if run:
        out.append(run.decode("utf-8", errors="replace"))
    return "".join(out)


def encode_batch(texts: Sequence[str], max_len: int, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Encode each text: (ids int32[B, max_len], mask bool[B, max_len]); keywords as `encode`."""
    if len(texts) == 0:
        return np.zeros((0, max_len), np.int32), np.zeros((0, max_len), bool)
    pairs = [encode(t, max_len, **kw) for t in texts]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def decode_batch(ids: np.ndarray, *, skip_special: bool = False) -> list[str]:
    """Decode each row of ids [B, L] (NumPy or JAX)."""
    arr = np.asarray(ids)
    if arr.ndim != 2:
        raise ValueError(f"tokenizer.decode_batch ids: expected a 2-D array [B, L], got shape {arr.shape}")
    return [decode(row, skip_special=skip_special) for row in arr]
