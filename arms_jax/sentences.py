"""Context sentences assembled inside `jit` from a table of pre-tokenized fragments.

Strings cannot exist in a jitted function, so every word a sentence may use is
tokenized once on the host into a `Fragments` table (ids int32[F, W], lens
int32[F]); a sentence is a fixed-length vector of fragment indices (row 0 is
the empty fragment) which `assemble` turns into (ids int32[L], mask bool[L])
with gathers only, so it jits, vmaps and never recompiles.

Sentences:
  embodied state  "<state>left arm grasping mug; right arm idle; path clear"
                  from primitive ids [2], held/target class ids [2] (-1 none)
                  and the collision flag
  memory          "<memory>earlier the right arm stowed the carrot second, the
                  banana first" from a recall query against `arms_jax.memory`;
                  "<memory>nothing earlier matches" when nothing does; empty
                  (fully masked) in memory mode `none` or with no active query

Vocabularies default to the world's: object classes `sim_mjx.objects.CLASS_NAMES`,
verbs `sim_mjx.oracle.VERB_OF_DEST` (past tense, indexed by the memory's verb
id = the completion event's destination) and primitives
`sim_mjx.expert.PRIMITIVES` (the embodied-state head's classes, 0 = idle);
callers may pass their own.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import memory as memory_lib
from models import tokenizer as tok

_GERUND = {"idle": "idle", "reach": "reaching", "grasp": "grasping", "lift": "lifting",
           "transport": "transporting", "place": "placing", "release": "releasing", "retreat": "retreating"}
_ORDINAL_WORDS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth",
                  "tenth", "eleventh", "twelfth")
_MAX_DIGITS = 7
_ORD_PIECES = 2 + _MAX_DIGITS  # word or (space, digits..., suffix)
_ITEM_PIECES = 6 + _ORD_PIECES


def _gerund(primitive: str) -> str:
    return _GERUND.get(primitive, primitive)


@dataclasses.dataclass(frozen=True, eq=False)
class Fragments:
    """Pre-tokenized fragments: ids int32[F, W] (PAD beyond lens), lens int32[F], name -> row."""
    ids: np.ndarray
    lens: np.ndarray
    rows: dict
    classes: tuple[str, ...]
    verbs: tuple[str, ...]
    primitives: tuple[str, ...]

    def row(self, name: str) -> int:
        return self.rows[name]


@functools.lru_cache(maxsize=8)
def fragments(classes: Optional[tuple[str, ...]] = None, verbs: Optional[tuple[str, ...]] = None,
              primitives: Optional[tuple[str, ...]] = None) -> Fragments:
    """The fragment table for these vocabularies (None: the world's, see the module docstring)."""
    if classes is None:
        from sim_mjx.objects import CLASS_NAMES as classes
    if verbs is None:
        from sim_mjx.oracle import VERB_OF_DEST as verbs
    if primitives is None:
        from sim_mjx.expert import PRIMITIVES as primitives
    for name, vocab in (("classes", classes), ("verbs", verbs), ("primitives", primitives)):
        if len(vocab) == 0 or not all(isinstance(v, str) and v for v in vocab):
            raise ValueError(f"sentences.fragments {name}: expected a non-empty tuple of non-empty str, got {vocab!r}")
    pieces: list[tuple[str, np.ndarray]] = [("", np.zeros(0, np.int32))]

    def add(name: str, text: str, prefix: Sequence[str] = ()) -> None:
        pieces.append((name, tok.encode_fragment(text, prefix)))

    add("<memory>", "", ("<memory>",))
    add("<state>", "", ("<state>",))
    for text in ("earlier", "nothing earlier matches", ",", " the", " the left arm", " the right arm",
                 " ", "st", "nd", "rd", "th", "left arm", "; right arm", "; path clear", "; collision ahead"):
        add(text, text)
    for i, c in enumerate(classes):
        add(f"class:{i}", " " + c.replace("_", " "))
    for i, v in enumerate(verbs):
        add(f"verb:{i}", " " + v)
    for i, v in enumerate(verbs):
        add(f"passive:{i}", " was " + v)
    for i, p in enumerate(primitives):
        add(f"primitive:{i}", " " + _gerund(p))
    for i, w in enumerate(_ORDINAL_WORDS):
        add(f"ordinal:{i}", " " + w)
    for d in range(10):
        add(f"digit:{d}", str(d))
    width = max(len(ids) for _, ids in pieces)
    table = np.zeros((len(pieces), width), np.int32)
    for r, (_, ids) in enumerate(pieces):
        table[r, :len(ids)] = ids
    return Fragments(ids=table, lens=np.array([len(ids) for _, ids in pieces], np.int32),
                     rows={name: r for r, (name, _) in enumerate(pieces)},
                     classes=tuple(classes), verbs=tuple(verbs), primitives=tuple(primitives))


def assemble(frags: Fragments, pieces: jax.Array, max_len: int) -> tuple[jax.Array, jax.Array]:
    """Concatenate fragments: pieces int32[P] (0 = empty) -> (ids int32[max_len], mask bool[max_len]).

    Text beyond `max_len` is cut.
    """
    table, lens = jnp.asarray(frags.ids), jnp.asarray(frags.lens)
    pieces = jnp.asarray(pieces, jnp.int32)
    plen = lens[pieces]
    ends = jnp.cumsum(plen)
    pos = jnp.arange(max_len, dtype=jnp.int32)
    j = jnp.clip(jnp.searchsorted(ends, pos, side="right"), 0, pieces.shape[0] - 1)
    local = jnp.clip(pos - (ends[j] - plen[j]), 0, table.shape[1] - 1)
    mask = pos < ends[-1]
    return jnp.where(mask, table[pieces[j], local], tok.PAD).astype(jnp.int32), mask


def _indexed(frags: Fragments, kind: str, idx: jax.Array, count: int) -> jax.Array:
    """Row of `kind:idx`, or the empty fragment when idx is outside [0, count)."""
    first = frags.row(f"{kind}:0")
    return jnp.where((idx >= 0) & (idx < count), first + idx, 0).astype(jnp.int32)


def _ordinal_pieces(frags: Fragments, ordinal: jax.Array) -> jax.Array:
    """int32[_ORD_PIECES]: " second" for 0-based ordinal 1; " 23rd" past the words; empty if < 0."""
    n = ordinal + 1
    word = _indexed(frags, "ordinal", ordinal, len(_ORDINAL_WORDS))
    numeric = (ordinal >= len(_ORDINAL_WORDS))
    powers = 10 ** jnp.arange(_MAX_DIGITS - 1, -1, -1)
    digits = jnp.where(numeric & (n >= powers), frags.row("digit:0") + (n // powers) % 10, 0)
    last, tens = n % 10, (n // 10) % 10
    suffix = jnp.where((tens == 1) | (last == 0) | (last > 3), frags.row("th"),
                       jnp.array([frags.row("th"), frags.row("st"), frags.row("nd"), frags.row("rd")])[
                           jnp.clip(last, 0, 3)])
    head = jnp.where(numeric, frags.row(" "), word)
    out = jnp.concatenate([head[None], digits, jnp.where(numeric, suffix, 0)[None]])
    return jnp.where(ordinal >= 0, out, 0).astype(jnp.int32)


def memory_sentence(frags: Fragments, mem: memory_lib.Memory, q: memory_lib.Query, max_len: int,
                    items: int) -> tuple[jax.Array, jax.Array]:
    """The recall sentence for query `q`: (ids int32[max_len], mask bool[max_len]).

    Names up to `items` matching entries, the answer first; consecutive entries
    by the same arm with the same verb share "the <arm> arm <verb>"; an arm-less entry (mode
    no_agent_tags) reads "the <class> was <verb>"; an unknown ordinal (mode
    no_temporal_order) is left out.
    """
    slots, ok, ords = memory_lib.mentions(mem, q, items)
    arms = jnp.where(ok, mem.arm[slots], -2)
    verbs = mem.verb[slots]
    first = jnp.arange(items) == 0
    same = ~first & (arms == jnp.roll(arms, 1)) & (verbs == jnp.roll(verbs, 1))  # as the previous item
    n_verbs = len(frags.verbs)

    def item(i_ok, i, arm, same, verb, cls, ordinal):
        known_arm = arm >= 0
        verb_active, verb_passive = _indexed(frags, "verb", verb, n_verbs), _indexed(frags, "passive", verb, n_verbs)
        arm_piece = jnp.where(arm == memory_lib.LEFT, frags.row(" the left arm"), frags.row(" the right arm"))
        row = jnp.stack([
            jnp.where(i > 0, frags.row(","), 0),
            jnp.where(known_arm & ~same, arm_piece, 0),
            jnp.where(known_arm & ~same, verb_active, 0),
            jnp.asarray(frags.row(" the")),
            _indexed(frags, "class", cls, len(frags.classes)),
            jnp.where(~known_arm & ~same, verb_passive, 0),
        ]).astype(jnp.int32)
        return jnp.where(i_ok, jnp.concatenate([row, _ordinal_pieces(frags, ordinal)]), 0)

    body = jax.vmap(item)(ok, jnp.arange(items), arms, same, verbs, mem.obj_class[slots], ords).reshape(-1)
    any_ok = ok.any()
    head = jnp.stack([jnp.asarray(frags.row("<memory>")),
                      jnp.where(any_ok, frags.row("earlier"), frags.row("nothing earlier matches"))])
    # mode none (data, not a branch): the sentence is empty, as it is with no active query
    said = q.active & (mem.mode != memory_lib.NONE)
    pieces = jnp.where(said, jnp.concatenate([head.astype(jnp.int32), body]), 0)
    return assemble(frags, pieces, max_len)


def longest(frags: Fragments, kind: str) -> int:
    """Length in tokens of the longest `kind:i` fragment."""
    return max(int(frags.lens[r]) for name, r in frags.rows.items() if name.startswith(kind + ":"))


def state_sentence_max_len(frags: Fragments) -> int:
    """Tokens of the longest embodied-state sentence these vocabularies can make."""
    fixed = sum(int(frags.lens[frags.row(n)]) for n in ("<state>", "left arm", "; right arm"))
    tail = max(int(frags.lens[frags.row(n)]) for n in ("; path clear", "; collision ahead"))
    return fixed + tail + 2 * (longest(frags, "primitive") + longest(frags, "class"))


def memory_sentence_max_len(frags: Fragments, items: int) -> int:
    """Tokens of the longest memory sentence naming `items` entries."""
    lens = lambda *names: sum(int(frags.lens[frags.row(n)]) for n in names)  # noqa: E731
    arm = max(lens(" the left arm"), lens(" the right arm")) + longest(frags, "verb")
    who = max(arm, longest(frags, "passive"))
    ordinal = max(longest(frags, "ordinal"), lens(" ", "th") + _MAX_DIGITS)
    per_item = lens(",", " the") + who + longest(frags, "class") + ordinal
    return lens("<memory>") + max(lens("earlier"), lens("nothing earlier matches")) + items * per_item


def state_sentence(frags: Fragments, primitive: jax.Array, obj_class: jax.Array, collision: jax.Array,
                   max_len: int) -> tuple[jax.Array, jax.Array]:
    """The embodied-state sentence: (ids int32[max_len], mask bool[max_len]).

    primitive int32[2] (left, right) indexes `frags.primitives` (0 = idle);
    obj_class int32[2] is the object each arm handles (-1 none; not said while
    idle); collision: the arms are on a colliding path.
    """
    primitive = jnp.asarray(primitive, jnp.int32)
    obj_class = jnp.asarray(obj_class, jnp.int32)
    n_prim = len(frags.primitives)

    def arm_pieces(p, c):
        shown = (p > 0) & (c >= 0)
        return jnp.stack([_indexed(frags, "primitive", p, n_prim),
                          jnp.where(shown, _indexed(frags, "class", c, len(frags.classes)), 0)])

    left, right = arm_pieces(primitive[0], obj_class[0]), arm_pieces(primitive[1], obj_class[1])
    tail = jnp.where(jnp.asarray(collision, bool), frags.row("; collision ahead"), frags.row("; path clear"))
    pieces = jnp.concatenate([jnp.array([frags.row("<state>"), frags.row("left arm")]), left,
                              jnp.array([frags.row("; right arm")]), right, tail[None]]).astype(jnp.int32)
    return assemble(frags, pieces, max_len)
