"""eval.paraphrase: the guard texts, their labels and the scores (the training itself is run by hand)."""
from __future__ import annotations

import numpy as np
import pytest

from eval import paraphrase as P
from models import tokenizer
from sim_mjx import language, objects, streams


def test_guard_texts_are_of_their_split_and_labels_follow_class_or_category():
    d = P.guard_texts("heldout", 60, seed=3)
    texts = tokenizer.decode_batch(d["ids"], skip_special=True)
    train_starts = [t.split("{")[0] for t in language.templates()["guard"]["train"]]
    held_starts = [t.split("{")[0] for t in language.templates()["guard"]["heldout"]]
    for text, lab in zip(texts, d["label"]):
        assert any(text.startswith(h) for h in held_starts) and not any(text.startswith(s) for s in train_starts)
        on = [objects.CLASS_NAMES[c].replace("_", " ") for c in np.flatnonzero(lab)]
        if len(on) == 1 and on[0] in text:
            continue                                   # a class guard names its class
        classes = np.flatnonzero(lab)                  # a category guard: every class of one category
        cats = {int(streams.CLASS_CATEGORY[c]) for c in classes}
        assert len(cats) == 1, text
        cat = cats.pop()
        assert streams.CATEGORIES[cat] in text and len(classes) == (streams.CLASS_CATEGORY == cat).sum()
    assert set(d["paraphrase"]) == {0, 1} and d["label"].shape == (60, len(objects.CLASS_NAMES))


def test_scores_against_known_answers():
    label = np.array([[True, False, False], [False, True, False]])
    logits = np.array([[2.0, -1.0, 1.0], [-3.0, 4.0, -2.0]])     # one false positive in guard 0
    s = P.scores(logits, label)
    assert s["recall"] == 100.0 and s["fpr"] == 25.0 and s["exact"] == 50.0
    assert s["wrongly_lit"] == {"class": "2", "percent": 50.0}     # class 2, in one guard of two
    assert P.scores(logits, logits > 0)["wrongly_lit"] is None
    assert s["accuracy"] == pytest.approx(100 * 5 / 6) and s["n"] == 2
    assert s["bce"] == pytest.approx(np.mean(np.log1p(np.exp(-np.abs(logits))) + np.maximum(logits, 0)
                                             - logits * label))


def test_bad_gate_text_is_a_clear_error(capsys):
    assert P.main(["--gate-text", "bag", "--steps", "1"]) == 2
    assert "gate_text: expected one of 'mean', 'match', 'match_max', got 'bag'" in capsys.readouterr().err


def test_background_adds_a_scene_with_nothing_to_see():
    """--background K: K learned tokens beside every class, and a last column with only them in view,
    which no class token can reach."""
    import dataclasses

    import jax
    from models.config import PRESETS
    cfg = dataclasses.replace(PRESETS["tiny"], gate_text="match_max", dtype="float32")
    d = P.guard_texts("train", 6, seed=1)
    params, logits = P.train_gate(cfg, 2, 4, 1e-3, 0, d, progress=False, background=3)
    assert params["background"].shape == (3, cfg.width)
    lg = np.asarray(logits(params, d["ids"], d["mask"]))
    assert lg.shape == (6, len(objects.CLASS_NAMES) + 1)
    other = {**params, "classes": jax.random.normal(jax.random.key(5), params["classes"].shape)}
    lg2 = np.asarray(logits(other, d["ids"], d["mask"]))
    np.testing.assert_allclose(lg2[:, -1], lg[:, -1], rtol=1e-6)          # nothing of a class is in view
    assert not np.allclose(lg2[:, :-1], lg[:, :-1])
