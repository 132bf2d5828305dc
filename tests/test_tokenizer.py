"""Byte-level tokenizer: ids are the UTF-8 bytes shifted past the specials; round trips; padding."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from models import tokenizer as tok


def test_constants():
    assert tok.PAD == 0 and tok.VOCAB_SIZE == 256 + tok.NUM_SPECIAL
    assert len(set(tok.SPECIALS.values())) == len(tok.SPECIAL_NAMES)
    for name in ("<gate>", "<state>", "<memory>", "<instr>", "<guard>", "<recall>"):
        assert 0 < tok.special(name) < tok.BYTE_OFFSET
    with pytest.raises(ValueError, match="tokenizer special"):
        tok.special("<memroy>")


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=40))
def test_ids_are_utf8_bytes_and_round_trip(text):
    ids, mask = tok.encode(text, 200)
    data = text.encode("utf-8")
    assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == mask.shape == (200,)
    assert ids[0] == tok.BOS and ids[len(data) + 1] == tok.EOS
    np.testing.assert_array_equal(ids[1:1 + len(data)] - tok.BYTE_OFFSET, np.frombuffer(data, np.uint8))
    assert mask.sum() == len(data) + 2 and not ids[~mask].any() and mask[:len(data) + 2].all()
    assert tok.decode(ids, skip_special=True) == text
    assert tok.decode(ids) == "<bos>" + text + "<eos>"


@settings(max_examples=150, deadline=None)
@given(st.text(min_size=1, max_size=30), st.integers(3, 20))
def test_truncation_keeps_whole_characters(text, max_len):
    ids, mask = tok.encode(text, max_len)
    out = tok.decode(ids, skip_special=True)
    assert text.startswith(out)  # a prefix, never a broken character
    assert "\ufffd" not in out or "\ufffd" in text
    assert ids[mask][-1] == tok.EOS
    room = max_len - 2
    assert len(out.encode("utf-8")) > room - 4 or out == text  # cut at most one 4-byte char early


def test_prefix_truncate_errors_and_batch():
    ids, mask = tok.encode("cup", 8, bos=False, eos=False, prefix=("<state>",))
    assert ids.tolist() == [tok.STATE] + [b + tok.BYTE_OFFSET for b in b"cup"] + [0] * 4
    assert tok.decode(ids) == "<state>cup"
    with pytest.raises(ValueError, match="does not fit"):
        tok.encode("a long text", 4, truncate=False)
    with pytest.raises(ValueError, match="max_len"):
        tok.encode("x", 1)
    with pytest.raises(ValueError, match=r"ids in \[0, 272\)"):
        tok.decode([5, 999])
    b_ids, b_mask = tok.encode_batch(["banana", "héllo ✋"], 16)
    assert b_ids.shape == (2, 16) and b_mask.shape == (2, 16)
    assert tok.decode_batch(b_ids, skip_special=True) == ["banana", "héllo ✋"]
    frag = tok.encode_fragment(" the carrot", prefix=("<memory>",))
    assert tok.decode(frag) == "<memory> the carrot" and frag.dtype == np.int32


def test_a_cut_instruction_warns_once_naming_the_field_and_the_length_needed():
    text = "whenever a milk carton appears, stow it in the bin when you are free"   # 68 bytes
    tok._CUT_WARNED.discard(("policy.instr_len", 48))
    with pytest.warns(tok.InstructionCutWarning, match=r"policy.instr_len=48: .* 68 bytes .* >= 71"):
        assert tok.warn_if_cut(text, 48, 3, "policy.instr_len")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert tok.warn_if_cut(text, 48, 3, "policy.instr_len")      # cut again, said once
        assert not tok.warn_if_cut(text, 71, 3, "policy.instr_len")  # fits: no warning
