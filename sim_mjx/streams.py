"""The stream composer: seeded, fixed-shape event programs for staged never-reset streams.

A `StreamProgram` is what "the person" and "the operator" will do in one
episode of a stream: which object appears in which slot, where and when, and
which instruction is spoken when. It is a pytree of fixed-shape arrays, made
by `compose(key, family)` inside `jit`/`vmap` (so thousands of streams are
composed on the accelerator at once) and consumed tick by tick by the env
and the oracle. The program never says *how* to act or what a recall refers
to: the oracle resolves that from what the arms actually did.

The four families of the Online protocol (paper §3.7):

* **A** guard during foreground: one arm clears two items into the box while
  a guard ("whenever a fruit appears, stow it in the bin") fires on an object
  placed on the other side, and a non-matching distractor appears.
* **B** recall: a guard stows two objects (a same-class pair half the time),
  one from each side so each arm stows one; then a recall instruction about
  the robot's own past ("the second one you stowed", "the first banana",
  "the one the left arm stowed") asks to move one of them into the box.
* **C** relocate: the robot moves an item to the tray; the person then places
  an identical one on the table; "put the <item> you moved into the bin"
  refers to the one the robot displaced, not the one in view.
* **D** overload: the foreground keeps one arm busy and a guard keeps the
  other busy (holding its object) when two more objects appear, within reach
  of both arms, under two guards of different spoken priority; the higher
  tier must be served first by whichever arm frees up.

Slots host one geom kind each (`Scene.slot_kind`), so each role of a family
draws its class from the classes of its slot's kind.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError
from sim_mjx import language, objects

FAMILIES = ("A", "B", "C", "D")
MAX_EVENTS = 6     # object appearances per episode
MAX_INSTR = 3      # instructions per episode
BIN, BOX, TRAY = (language.RECEPTACLES.index(n) for n in ("bin", "box", "tray"))
FG, GUARD, RECALL_ORD, RECALL_CLASS, RECALL_ARM, RELOCATE = range(len(language.KINDS))

# Spawn cells on the table (x, y) in metres, in front of the receptacles; the
# left arm stands at x = -0.25, the right at x = +0.25 (sim_mjx.scene).
_CELLS_X = np.array([-0.34, -0.24, -0.14, 0.0, 0.14, 0.24, 0.34])
_CELLS_Y = np.array([0.20, 0.30])
CELLS = np.stack(np.meshgrid(_CELLS_X, _CELLS_Y, indexing="ij"), -1).reshape(-1, 2)  # [14, 2]
ZONES = {
    "left": CELLS[:, 0] < -0.1,
    "right": CELLS[:, 0] > 0.1,
    "middle": np.abs(CELLS[:, 0]) < 0.2,
    "any": np.ones(len(CELLS), bool),
}
CELL_JITTER = 0.015

CATEGORIES: tuple[str, ...] = tuple(dict.fromkeys(c.category for c in objects.CLASSES))
CLASS_CATEGORY = np.array([CATEGORIES.index(c.category) for c in objects.CLASSES], np.int32)
FRUIT = CATEGORIES.index("fruit")


class StreamProgram(NamedTuple):
    """One episode's events. Shapes: E = MAX_EVENTS appearances, N = MAX_INSTR instructions.

    ev_*: appearance e puts a new object (unique id `ev_obj`) of class
    `ev_class` into slot `ev_slot` at tick `ev_tick`, resting at table (x, y)
    `ev_pos` with yaw `ev_yaw`; `ev_valid` masks unused rows.
    in_*: instruction n is spoken at `in_tick`; its fields are those of
    `language.Instr` (kind, what, by_class, dest, ordinal, arm, priority,
    paraphrase). `family` indexes FAMILIES; `length` is the episode's ticks.
    """
    family: jax.Array
    length: jax.Array
    ev_valid: jax.Array
    ev_tick: jax.Array
    ev_slot: jax.Array
    ev_class: jax.Array
    ev_obj: jax.Array
    ev_pos: jax.Array
    ev_yaw: jax.Array
    in_valid: jax.Array
    in_tick: jax.Array
    in_kind: jax.Array
    in_what: jax.Array
    in_by_class: jax.Array
    in_dest: jax.Array
    in_ordinal: jax.Array
    in_arm: jax.Array
    in_priority: jax.Array
    in_paraphrase: jax.Array


@dataclasses.dataclass(frozen=True)
class Composer:
    """Composes programs for a scene's slot layout.

    slot_kind: geom kind per slot (`Scene.slot_kind`); allowed_classes: class
    ids streams may use (default all); length: ticks per episode;
    skill_ticks: the expert's ticks for one pick-and-place (spaces events so
    the staged situation happens, e.g. both arms busy in family D);
    paraphrases: templates per kind to draw from (the split's count).
    """
    slot_kind: tuple[str, ...]
    length: int = 1500
    skill_ticks: int = 260
    allowed_classes: tuple[int, ...] = tuple(range(len(objects.CLASSES)))
    paraphrases: int = 2

    def slots(self, kind: str) -> list[int]:
        return [s for s, k in enumerate(self.slot_kind) if k == kind]

    def check(self) -> None:
        """ConfigError unless every family can be staged with these slots."""
        need = {"sphere": 2, "capsule": 2, "box": 2, "hull": 2}
        for kind, n in need.items():
            if len(self.slots(kind)) < n:
                raise ConfigError(f"sim.num_slots: the stream families need at least {n} slots of kind "
                                  f"{kind!r} (slot s has kind KINDS[s % 4]); got {len(self.slots(kind))} — "
                                  f"use num_slots >= 8")
        if self.length < 5 * self.skill_ticks:
            raise ConfigError(f"stream.ticks: expected >= {5 * self.skill_ticks} (five pick-and-place skills), "
                              f"got {self.length}")

    def class_mask(self, kind: str, category: int | None = None, exclude_category: int | None = None) -> np.ndarray:
        """bool[C] of allowed classes of `kind` (optionally in / not in a category)."""
        m = np.zeros(len(objects.CLASSES), bool)
        for i in self.allowed_classes:
            c = objects.CLASSES[i]
            if c.kind != kind:
                continue
            if category is not None and CLASS_CATEGORY[i] != category:
                continue
            if exclude_category is not None and CLASS_CATEGORY[i] == exclude_category:
                continue
            m[i] = True
        if not m.any():
            raise ConfigError(f"sim.object_classes: no allowed class of kind {kind!r}"
                              + (f" in category {CATEGORIES[category]!r}" if category is not None else ""))
        return m


# ------------------------------------------------------------------ helpers

def _choice(key, mask: np.ndarray | jax.Array) -> jax.Array:
    """A uniformly random index among the True entries of `mask`."""
    return jax.random.categorical(key, jnp.where(jnp.asarray(mask), 0.0, -jnp.inf))


def _uniform_int(key, lo, hi) -> jax.Array:
    """An int32 uniformly in [lo, hi] (traced bounds allowed)."""
    return (lo + jnp.floor(jax.random.uniform(key) * (hi - lo + 1))).astype(jnp.int32)


class _Builder:
    """Accumulates events and instructions of one program; rows are filled in order."""

    def __init__(self, key, comp: Composer, family: int):
        self.key, self.comp, self.family = key, comp, family
        self.used = jnp.zeros(len(CELLS), bool)
        self.ev: list[dict] = []
        self.ins: list[dict] = []

    def split(self):
        self.key, k = jax.random.split(self.key)
        return k

    def place(self, slot: int, cls, tick, zone: str) -> None:
        cell = _choice(self.split(), jnp.asarray(ZONES[zone]) & ~self.used)
        self.used = self.used.at[cell].set(True)
        jitter = jax.random.uniform(self.split(), (2,), minval=-CELL_JITTER, maxval=CELL_JITTER)
        yaw = jax.random.uniform(self.split(), (), minval=-0.4, maxval=0.4)
        self.ev.append(dict(tick=jnp.asarray(tick, jnp.int32), slot=slot, cls=jnp.asarray(cls, jnp.int32),
                            pos=jnp.asarray(CELLS, jnp.float32)[cell] + jitter, yaw=yaw))

    def say(self, kind: int, tick, what=-1, by_class=True, dest=BIN, ordinal=-1, arm=-1, priority=0) -> None:
        para = jax.random.randint(self.split(), (), 0, self.comp.paraphrases)
        self.ins.append(dict(tick=jnp.asarray(tick, jnp.int32), kind=kind, what=jnp.asarray(what, jnp.int32),
                             by_class=jnp.asarray(by_class, bool), dest=jnp.asarray(dest, jnp.int32),
                             ordinal=jnp.asarray(ordinal, jnp.int32), arm=jnp.asarray(arm, jnp.int32),
                             priority=jnp.asarray(priority, jnp.int32), para=para))

    def build(self) -> StreamProgram:
        E, N = MAX_EVENTS, MAX_INSTR
        assert len(self.ev) <= E and len(self.ins) <= N, (len(self.ev), len(self.ins))

        def col(rows, name, n, fill, dtype):
            vals = [jnp.asarray(r[name], dtype) for r in rows]
            pad = [jnp.full(jnp.shape(vals[0]) if vals else (), fill, dtype)] * (n - len(vals))
            return jnp.stack(vals + pad)
        ev, ins = self.ev, self.ins
        last = self.comp.length - 1  # only short test configs reach it: real lengths are checked to fit
        for r in ev + ins:
            r["tick"] = jnp.minimum(r["tick"], last)
        return StreamProgram(
            family=jnp.int32(self.family), length=jnp.int32(self.comp.length),
            ev_valid=jnp.arange(E) < len(ev),
            ev_tick=col(ev, "tick", E, -1, jnp.int32), ev_slot=col(ev, "slot", E, 0, jnp.int32),
            ev_class=col(ev, "cls", E, 0, jnp.int32), ev_obj=jnp.where(jnp.arange(E) < len(ev), jnp.arange(E), -1),
            ev_pos=col(ev, "pos", E, 0.0, jnp.float32), ev_yaw=col(ev, "yaw", E, 0.0, jnp.float32),
            in_valid=jnp.arange(N) < len(ins),
            in_tick=col(ins, "tick", N, -1, jnp.int32), in_kind=col(ins, "kind", N, 0, jnp.int32),
            in_what=col(ins, "what", N, -1, jnp.int32), in_by_class=col(ins, "by_class", N, True, bool),
            in_dest=col(ins, "dest", N, 0, jnp.int32), in_ordinal=col(ins, "ordinal", N, -1, jnp.int32),
            in_arm=col(ins, "arm", N, -1, jnp.int32), in_priority=col(ins, "priority", N, 0, jnp.int32),
            in_paraphrase=col(ins, "para", N, 0, jnp.int32),
        )


def _fruit_slot_and_class(b: _Builder, kind_pick, slot_index: int = 0):
    """A fruit (sphere or capsule kind, chosen by `kind_pick`) for the `slot_index`-th slot of that kind."""
    comp = b.comp
    s_sph, s_cap = comp.slots("sphere")[slot_index], comp.slots("capsule")[slot_index]
    c_sph = _choice(b.split(), comp.class_mask("sphere", FRUIT))
    c_cap = _choice(b.split(), comp.class_mask("capsule", FRUIT))
    return jnp.where(kind_pick, s_cap, s_sph), jnp.where(kind_pick, c_cap, c_sph)


# ------------------------------------------------------------------ families

def _family_a(key, comp: Composer) -> StreamProgram:
    b = _Builder(key, comp, 0)
    cups = comp.slots("hull")[:2]
    for s in cups:
        b.place(s, _choice(b.split(), comp.class_mask("hull")), 0, "left")
    by_class = jax.random.bernoulli(b.split())
    # The fruit's slot kind is static per slot, so choose sphere vs capsule with a select.
    kind_pick = jax.random.bernoulli(b.split())
    s_f, c_f = _fruit_slot_and_class(b, kind_pick)
    # events must be appended with a static slot: place both candidates' data via where
    t_f = _uniform_int(b.split(), comp.skill_ticks // 6, comp.skill_ticks)
    b.place(s_f, c_f, t_f, "right")
    distractor = _choice(b.split(), comp.class_mask("box", exclude_category=FRUIT))
    b.place(comp.slots("box")[0], distractor, _uniform_int(b.split(), comp.skill_ticks // 6, 2 * comp.skill_ticks),
            "right")
    b.say(FG, 0, what=CATEGORIES.index("cup"), by_class=False, dest=BOX)
    b.say(GUARD, 0, what=jnp.where(by_class, c_f, FRUIT), by_class=by_class, dest=BIN,
          priority=jax.random.randint(b.split(), (), 0, language.PRIORITY_TIERS))
    return b.build()


def _family_b(key, comp: Composer) -> StreamProgram:
    b = _Builder(key, comp, 1)
    kind_pick = jax.random.bernoulli(b.split())
    s1, c1 = _fruit_slot_and_class(b, kind_pick, 0)
    same = jax.random.bernoulli(b.split())
    # A distinct second fruit comes from the other geom kind, so it always differs in class.
    s2, c_other = _fruit_slot_and_class(b, jnp.where(same, kind_pick, ~kind_pick), 1)
    c2 = jnp.where(same, c1, c_other)
    t1 = _uniform_int(b.split(), comp.skill_ticks // 13, comp.skill_ticks // 3)
    t2 = t1 + _uniform_int(b.split(), comp.skill_ticks // 2, comp.skill_ticks)
    first_left = jax.random.bernoulli(b.split())
    # Zones decide which arm can stow which object (each side is out of the other arm's easy reach).
    # Static zones, so swap the order of *events* instead: the left-zone object is placed first or second.
    b.place(s1, c1, jnp.where(first_left, t1, t2), "left")
    b.place(s2, c2, jnp.where(first_left, t2, t1), "right")
    b.place(comp.slots("box")[0], _choice(b.split(), comp.class_mask("box", exclude_category=FRUIT)),
            _uniform_int(b.split(), comp.skill_ticks // 4, 2 * comp.skill_ticks), "middle")
    b.say(GUARD, 0, what=FRUIT, by_class=False, dest=BIN)
    t_recall = jnp.maximum(t1, t2) + 2 * comp.skill_ticks
    which = jax.random.randint(b.split(), (), 0, 3)  # 0 ordinal, 1 class, 2 arm
    ordinal = jax.random.randint(b.split(), (), 0, len(language.ORDINALS))
    # "the second apple" needs two apples: with distinct classes ask for the first of one class.
    ordinal_cls = jnp.where(same, ordinal, 0)
    cls_asked = jnp.where(same | jax.random.bernoulli(b.split()), c1, c2)
    kind = jnp.array([RECALL_ORD, RECALL_CLASS, RECALL_ARM])[which]
    b.say(kind, t_recall, what=jnp.where(which == 1, cls_asked, -1), by_class=True, dest=BOX,
          ordinal=jnp.where(which == 0, ordinal, jnp.where(which == 1, ordinal_cls, -1)),
          arm=jnp.where(which == 2, jax.random.randint(b.split(), (), 0, 2), -1))
    return b.build()


def _family_c(key, comp: Composer) -> StreamProgram:
    b = _Builder(key, comp, 2)
    cls = _choice(b.split(), comp.class_mask("box"))
    box_slots = comp.slots("box")
    b.place(box_slots[0], cls, 0, "right")
    t_dup = comp.skill_ticks + _uniform_int(b.split(), comp.skill_ticks // 13, comp.skill_ticks // 3)
    b.place(box_slots[1], cls, t_dup, "middle")
    b.say(FG, 0, what=cls, by_class=True, dest=TRAY)
    b.say(RELOCATE, t_dup + _uniform_int(b.split(), comp.skill_ticks // 13, comp.skill_ticks // 4), what=cls,
          by_class=True, dest=BIN)
    return b.build()


def _family_d(key, comp: Composer) -> StreamProgram:
    b = _Builder(key, comp, 3)
    for s in comp.slots("hull")[:2]:
        b.place(s, _choice(b.split(), comp.class_mask("hull")), 0, "left")
    kind_pick = jax.random.bernoulli(b.split())
    s1, c1 = _fruit_slot_and_class(b, kind_pick, 0)
    s2, c2 = _fruit_slot_and_class(b, ~kind_pick, 1)
    t1 = _uniform_int(b.split(), comp.skill_ticks // 13, comp.skill_ticks // 4)
    # The late objects come while the guard arm *holds* the first fruit (its grasp ends about a third
    # of a skill after t1, its retreat about 5/6 of one): earlier, that arm would merely be on its way,
    # a lower-tier fruit not yet being served, and the staged "both arms busy" would not hold.
    t2 = t1 + _uniform_int(b.split(), comp.skill_ticks // 2, 3 * comp.skill_ticks // 5)
    t3 = t2 + _uniform_int(b.split(), comp.skill_ticks // 50, comp.skill_ticks // 6)
    b.place(s1, c1, t1, "right")
    # the two late objects sit where either arm reaches them, and both go to the bin, so whichever
    # arm frees first faces a real choice that only the spoken tiers decide
    b.place(s2, c2, t2, "middle")
    block = _choice(b.split(), comp.class_mask("box", exclude_category=FRUIT))
    b.place(comp.slots("box")[0], block, t3, "middle")
    # Two guards with different spoken tiers (1 = "when you are free", 2 = "right away"), randomly assigned.
    fruit_high = jax.random.bernoulli(b.split())
    b.say(FG, 0, what=CATEGORIES.index("cup"), by_class=False, dest=BOX)
    b.say(GUARD, 0, what=FRUIT, by_class=False, dest=BIN, priority=jnp.where(fruit_high, 2, 1))
    b.say(GUARD, 0, what=block, by_class=True, dest=BIN, priority=jnp.where(fruit_high, 1, 2))
    return b.build()


_FAMILY_FNS = (_family_a, _family_b, _family_c, _family_d)


def compose(key: jax.Array, family: jax.Array | int, comp: Composer) -> StreamProgram:
    """One episode program of `family` (0..3 = A..D; may be traced, so `vmap` mixes families)."""
    branches = [lambda k, f=f: f(k, comp) for f in _FAMILY_FNS]
    return jax.lax.switch(jnp.asarray(family, jnp.int32), branches, key)


def compose_batch(key: jax.Array, families: Sequence[int] | jax.Array, comp: Composer) -> StreamProgram:
    """Programs for a batch: `families[i]` for env i, keys split from `key`. Leading axis = batch."""
    families = jnp.asarray(families, jnp.int32)
    keys = jax.random.split(key, families.shape[0])
    return jax.vmap(lambda k, f: compose(k, f, comp))(keys, families)


def instructions(program: StreamProgram, split: str, class_names: tuple[str, ...] = objects.CLASS_NAMES,
                 path: str | None = None) -> list[tuple[int, str, int]]:
    """Host side: (tick, text, kind) of every valid instruction of one (unbatched) program."""
    p = jax.tree.map(np.asarray, program)
    out = []
    for n in np.flatnonzero(p.in_valid):
        ins = language.Instr(kind=int(p.in_kind[n]), what=int(p.in_what[n]), by_class=bool(p.in_by_class[n]),
                             dest=int(p.in_dest[n]), ordinal=int(p.in_ordinal[n]), arm=int(p.in_arm[n]),
                             priority=int(p.in_priority[n]), paraphrase=int(p.in_paraphrase[n]))
        out.append((int(p.in_tick[n]), language.render(ins, split, class_names, CATEGORIES, path), ins.kind))
    return out


# ------------------------------------------------------------------ staging

def _yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def stage(env, state, program: StreamProgram):
    """Apply the person's appearances due at the state's tick: place each object on the table.

    One env, unbatched (vmap for a batch); call before `env.step` every tick.
    The object rests upright at its class's rest height, rotated by the
    program's yaw, and carries the program's object id as its slot uid.
    """
    table = objects.class_table()
    half_h = jnp.asarray(table["rest_half_height"])
    rest_q = jnp.asarray(table["rest_quat"])
    t = state.info["t"]

    def place(e, st):
        due = program.ev_valid[e] & (program.ev_tick[e] == t)
        cls = program.ev_class[e]
        pos = jnp.concatenate([program.ev_pos[e], half_h[cls][None] + env.scene.table_height])
        quat = _quat_mul(_yaw_quat(program.ev_yaw[e]), rest_q[cls])
        placed = env.place_object(st, program.ev_slot[e], cls, pos, quat, uid=program.ev_obj[e])
        return jax.tree.map(lambda a, b: jnp.where(due, a, b), placed, st)
    return jax.lax.fori_loop(0, MAX_EVENTS, place, state)


def active_instructions(program: StreamProgram, t: jax.Array) -> jax.Array:
    """bool[N]: instructions spoken at or before tick `t`."""
    return program.in_valid & (program.in_tick <= t)
