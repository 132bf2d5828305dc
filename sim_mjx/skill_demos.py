"""Skill demonstrations: short, seeded, single-instruction episodes of six dual-arm skills.

Besides the never-reset staged streams, the ARMS Dataset (paper §3.7) holds
short *skill demonstrations* among same-class distractor pairs. A demo here is
an ordinary `streams.StreamProgram` (objects appear, one sentence is spoken at
tick 0) composed inside `jit`/`vmap` and acted by the same oracle
(`sim_mjx.oracle`) as the streams: the oracle's foreground rule, dispatch by
reach and arm distance, drop targets and collision serialization decide who
does what, so every label means what it means in a stream. What is new is
only the staging and the sentence:

| skill | staged | sentence (train template 0) | arm |
|---|---|---|---|
| `stow_bin` | target on either side | "put the apple in the bin" | the nearer one |
| `place_box` | target in the left half | "place the mug in the box" | left (only it reaches the box) |
| `place_tray` | target in the right half | "place the sponge on the tray" | right (only it reaches the tray) |
| `both_arms` | one target per side | "put the lime in the box and the carrot in the tray at the same time" | both |
| `bin_to_box` | target resting in the bin | "take the plum out of the bin and put it in the box" | left |
| `pick_side` | two of the target's class, one per side | "put the banana on the left in the bin" | that side's |

Every demo also has `distractor_pairs` (default 2) pairs of identical objects
of other classes on the table (two red blocks, two mugs, ...), which must stay
where they are; in `pick_side` the target's own twin is one more. All roles of
a demo use distinct geom kinds (so distinct classes), except the twin.
Distractors keep off the cells next to a target while others are free.

The foreground instruction of the program claims, by class, the objects
present when it is spoken (`oracle._open_tasks`); `pick_side` stages the
twin one tick later, so the program resolves "the one on the left" to one
object id while the robot sees two identical ones. `both_arms` speaks one
sentence that fills two program rows (one per arm); the dataset writes the
sentence once, in slot 0.

Program conventions: `family = len(streams.FAMILIES) + skill` (never a
stream family), `length` = the demo's ticks. Templates live in
`sim_mjx/data/skills.json` (train and held-out paraphrases, like
`sim_mjx/data/instructions.json`).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import ConfigError, did_you_mean
from sim_mjx import language, objects, oracle, streams

SKILLS = ("stow_bin", "place_box", "place_tray", "both_arms", "bin_to_box", "pick_side")
STOW_BIN, PLACE_BOX, PLACE_TRAY, BOTH_ARMS, BIN_TO_BOX, PICK_SIDE = range(len(SKILLS))
FAMILY_BASE = len(streams.FAMILIES)        # program.family of skill k is FAMILY_BASE + k
SIDES = ("left", "right")
MIN_TICKS = oracle.OracleConfig().expert.schedule_ticks + 1   # one whole pick-and-place from tick 0 (218)

# Table cells (streams.CELLS) by side. The box is out of the right arm's reach and the tray out of
# the left arm's (oracle.OracleConfig.reach), so their targets start in that arm's half.
_X = streams.CELLS[:, 0]
ZONES = {"left": _X < -0.1, "right": _X > 0.1, "sides": np.abs(_X) > 0.1,
         "left_half": _X <= 0.0, "right_half": _X >= 0.0, "any": np.ones(len(_X), bool)}
BIN_JITTER = (0.02, 0.015)                 # m: a bin_to_box target rests this near the bin's centre (x, y)
_SLOTS = {"stow_bin": ("what_one", "a_what", "dest"), "place_box": ("what_one", "a_what", "dest"),
          "place_tray": ("what_one", "a_what", "dest"), "both_arms": ("what_one", "dest", "what_two", "dest_two"),
          "bin_to_box": ("what_one", "dest"), "pick_side": ("what", "what_one", "side", "dest")}


@dataclasses.dataclass(frozen=True)
class SkillComposer:
    """Composes skill demos for a scene's slot layout.

    slot_kind: geom kind per slot (`Scene.slot_kind`); length: ticks per demo (>= MIN_TICKS);
    distractor_pairs: same-class pairs of non-target objects per demo (0..2; each needs a geom kind
    of its own with two slots); clearance: distractors keep their cell centres this far (m) from a
    target's while free cells allow (the cells are 10-14 cm apart; a neighbour closer than that can
    sit under an opening finger and spoil the first grasp); allowed_classes: class ids demos may
    use; paraphrases: paraphrase indices to draw (rendered modulo the split's template count; 6 is
    uniform over 2 or 3 templates); bin_center / bin_half: the bin's inner xy centre and half
    extents (m), where `bin_to_box` starts.
    Build with `for_scene`, which reads the bin from the scene.
    """
    slot_kind: tuple[str, ...]
    bin_center: tuple[float, float]
    bin_half: tuple[float, float]
    length: int = 260
    distractor_pairs: int = 2
    clearance: float = 0.15
    allowed_classes: tuple[int, ...] = tuple(range(len(objects.CLASSES)))
    paraphrases: int = 6

    @classmethod
    def for_scene(cls, scene, **kw) -> "SkillComposer":
        r = scene.receptacles["bin"]
        return cls(slot_kind=tuple(scene.slot_kind), bin_center=tuple(float(v) for v in r.pos[:2]),
                   bin_half=tuple(float(v) for v in r.half_size[:2]), **kw)

    def check(self) -> None:
        """ConfigError naming the field unless every skill can be staged."""
        if not isinstance(self.length, int) or self.length < MIN_TICKS:
            raise ConfigError(f"stream.skill_ticks: skill demos need an int >= {MIN_TICKS} ticks (one whole expert "
                              f"pick-and-place), got {self.length!r}")
        if not isinstance(self.distractor_pairs, int) or not 0 <= self.distractor_pairs <= 2:
            raise ConfigError(f"distractor_pairs: expected an int in [0, 2], got {self.distractor_pairs!r}")
        if not isinstance(self.clearance, (int, float)) or not 0.0 <= self.clearance < 1.0:
            raise ConfigError(f"clearance: expected a float in [0, 1) m, got {self.clearance!r}")
        if not isinstance(self.paraphrases, int) or self.paraphrases < 1:
            raise ConfigError(f"paraphrases: expected an int >= 1, got {self.paraphrases!r}")
        for kind in objects.KINDS:
            n = self.slot_kind.count(kind)
            if n < 2:
                raise ConfigError(f"sim.num_slots: skill demos need at least 2 slots of kind {kind!r} (slot s has "
                                  f"kind KINDS[s % 4]); got {n} — use num_slots >= 8")
            if not self.kind_classes()[objects.KINDS.index(kind)].any():
                raise ConfigError(f"sim.object_classes: skill demos need an allowed class of every kind; none of "
                                  f"kind {kind!r} is allowed")

    def kind_classes(self) -> np.ndarray:
        """bool[4, C]: allowed classes of each geom kind (objects.KINDS order)."""
        m = np.zeros((len(objects.KINDS), len(objects.CLASSES)), bool)
        for i in self.allowed_classes:
            m[objects.KINDS.index(objects.CLASSES[i].kind), i] = True
        return m

    def kind_slots(self) -> np.ndarray:
        """i32[4, 2]: the first two slots of each geom kind."""
        return np.array([[s for s, k in enumerate(self.slot_kind) if k == kind][:2] for kind in objects.KINDS],
                        np.int32)

    def stream_composer(self) -> streams.Composer:
        """The stream composer whose program builder the demos share."""
        return streams.Composer(slot_kind=self.slot_kind, length=self.length, skill_ticks=self.length,
                                allowed_classes=self.allowed_classes, paraphrases=self.paraphrases)


class SkillDemo(NamedTuple):
    """One demo (unbatched; a batch adds a leading axis to every field). E = streams.MAX_EVENTS.

    program: the StreamProgram the oracle acts in; skill: i32 index into SKILLS;
    target_obj i32[2]: object ids that must end in `target_dest` i32[2] (receptacle index), moved by
    `target_arm` i32[2] (0 left, 1 right); -1 marks an unused second target;
    distractor bool[E]: appearances that must stay untouched; side: i32 side the sentence names
    (0 left, 1 right, -1 none).
    """
    program: streams.StreamProgram
    skill: jax.Array
    target_obj: jax.Array
    target_dest: jax.Array
    target_arm: jax.Array
    distractor: jax.Array
    side: jax.Array


# ------------------------------------------------------------------ composing

class _Staging:
    """A streams program builder plus the skill's roles: kinds left, slots used, who is what."""

    def __init__(self, key, comp: SkillComposer, skill: int):
        self.comp = comp
        self.b = streams._Builder(key, comp.stream_composer(), FAMILY_BASE + skill)
        self.free_kinds = jnp.asarray(comp.kind_classes().any(1))
        self.slots = jnp.asarray(comp.kind_slots())
        self.classes = jnp.asarray(comp.kind_classes())
        self.distractor: list[bool] = []
        self.near = jnp.zeros(len(streams.CELLS), bool)   # cells within `clearance` of a target

    def kind(self) -> jax.Array:
        """A random geom kind no other role of the demo uses yet (taken)."""
        k = streams._choice(self.b.split(), self.free_kinds)
        self.free_kinds = self.free_kinds.at[k].set(False)
        return k

    def cls(self, kind) -> jax.Array:
        return streams._choice(self.b.split(), self.classes[kind])

    def put(self, slot, cls, zone: str, tick=0, role: str = "target") -> jax.Array:
        """Stage `cls` in `slot` on a free cell of `zone` at `tick`; returns the cell's xy [2].

        role: "target" (to be moved; keeps its surroundings clear), "distractor" (avoids the cells
        within `clearance` of a target while any other free cell is left: a neighbour there can sit
        under an opening finger) or "twin" (neither; `pick_side` decides later which one is named).
        """
        b = self.b
        free = jnp.asarray(ZONES[zone]) & ~b.used
        if role == "distractor":
            clear = free & ~self.near
            free = jnp.where(clear.any(), clear, free)
        cell = streams._choice(b.split(), free)
        b.used = b.used.at[cell].set(True)
        if role == "target":
            self.keep_clear(jnp.asarray(streams.CELLS, jnp.float32)[cell])
        jitter = jax.random.uniform(b.split(), (2,), minval=-streams.CELL_JITTER, maxval=streams.CELL_JITTER)
        xy = jnp.asarray(streams.CELLS, jnp.float32)[cell] + jitter
        self._event(slot, cls, tick, xy, jax.random.uniform(b.split(), (), minval=-0.4, maxval=0.4),
                    role == "distractor")
        return xy

    def keep_clear(self, xy) -> None:
        """Distractors staged from now on avoid the cells within `clearance` of the cell at xy [2]
        (while they can)."""
        cells = jnp.asarray(streams.CELLS, jnp.float32)
        centre = cells[jnp.argmin(jnp.linalg.norm(cells - xy, axis=-1))]
        self.near = self.near | (jnp.linalg.norm(cells - centre, axis=-1) < self.comp.clearance)

    def put_in_bin(self, slot, cls) -> None:
        """Stage `cls` in `slot` resting on the bin's floor near its centre, at tick 0."""
        jit = jnp.asarray(BIN_JITTER, jnp.float32)
        xy = jnp.asarray(self.comp.bin_center, jnp.float32) + jax.random.uniform(self.b.split(), (2,), minval=-jit,
                                                                                  maxval=jit)
        self._event(slot, cls, 0, xy, jax.random.uniform(self.b.split(), (), minval=-0.3, maxval=0.3), False)

    def _event(self, slot, cls, tick, xy, yaw, distractor: bool) -> None:
        self.b.ev.append(dict(tick=jnp.asarray(tick, jnp.int32), slot=jnp.asarray(slot, jnp.int32),
                              cls=jnp.asarray(cls, jnp.int32), pos=xy, yaw=yaw))
        self.distractor.append(distractor)

    def pairs(self) -> None:
        """`distractor_pairs` same-class pairs, each of a kind no other role uses, anywhere free."""
        for _ in range(self.comp.distractor_pairs):
            k = self.kind()
            c = self.cls(k)
            for j in range(2):
                self.put(self.slots[k, j], c, "any", role="distractor")

    def done(self, skill: int, target_obj, target_dest, target_arm, side=-1) -> SkillDemo:
        program = self.b.build()
        E = streams.MAX_EVENTS
        return SkillDemo(program=program, skill=jnp.int32(skill),
                         target_obj=jnp.asarray(target_obj, jnp.int32), target_dest=jnp.asarray(target_dest, jnp.int32),
                         target_arm=jnp.asarray(target_arm, jnp.int32),
                         distractor=jnp.asarray(self.distractor + [False] * (E - len(self.distractor)), bool),
                         side=jnp.asarray(side, jnp.int32))


def _one_target(key, comp: SkillComposer, skill: int, zone: str, dest: int) -> SkillDemo:
    st = _Staging(key, comp, skill)
    k = st.kind()
    c = st.cls(k)
    xy = st.put(st.slots[k, 0], c, zone)        # appearance 0 = object id 0
    st.pairs()
    st.b.say(streams.FG, 0, what=c, by_class=True, dest=dest)
    # the nearer arm (the oracle breaks the tie of equal distances for the left arm); the box is the
    # left arm's alone, the tray the right arm's
    arm = {streams.BIN: jnp.where(xy[0] > 0, 1, 0), streams.BOX: 0, streams.TRAY: 1}[dest]
    return st.done(skill, [0, -1], [dest, -1], [arm, -1])


def _stow_bin(key, comp):
    return _one_target(key, comp, STOW_BIN, "sides", streams.BIN)


def _place_box(key, comp):
    return _one_target(key, comp, PLACE_BOX, "left_half", streams.BOX)


def _place_tray(key, comp):
    return _one_target(key, comp, PLACE_TRAY, "right_half", streams.TRAY)


def _both_arms(key, comp):
    st = _Staging(key, comp, BOTH_ARMS)
    k1, k2 = st.kind(), st.kind()
    c1, c2 = st.cls(k1), st.cls(k2)
    st.put(st.slots[k1, 0], c1, "left")
    st.put(st.slots[k2, 0], c2, "right")
    st.pairs()
    st.b.say(streams.FG, 0, what=c1, by_class=True, dest=streams.BOX)
    st.b.say(streams.FG, 0, what=c2, by_class=True, dest=streams.TRAY)
    return st.done(BOTH_ARMS, [0, 1], [streams.BOX, streams.TRAY], [0, 1])


def _bin_to_box(key, comp):
    st = _Staging(key, comp, BIN_TO_BOX)
    k = st.kind()
    c = st.cls(k)
    st.put_in_bin(st.slots[k, 0], c)
    st.pairs()
    st.b.say(streams.FG, 0, what=c, by_class=True, dest=streams.BOX)
    return st.done(BIN_TO_BOX, [0, -1], [streams.BOX, -1], [0, -1])


def _pick_side(key, comp):
    st = _Staging(key, comp, PICK_SIDE)
    k = st.kind()
    c = st.cls(k)
    side = jax.random.randint(st.b.split(), (), 0, 2)
    to_side = jax.random.bernoulli(st.b.split())           # that side's receptacle, else the bin
    # Zones are static: object 0 goes to the left zone, object 1 to the right one. The named one is
    # staged at tick 0, where the foreground claims it; its twin arrives at tick 1. Only the named
    # one keeps its surroundings clear of distractors.
    xy = [st.put(st.slots[k, obj], c, zone, tick=jnp.where(side == obj, 0, 1), role="twin")
          for obj, zone in enumerate(SIDES)]
    st.keep_clear(jnp.where(side == 0, xy[0], xy[1]))
    st.pairs()
    dest = jnp.where(to_side, jnp.where(side == 0, streams.BOX, streams.TRAY), streams.BIN)
    st.b.say(streams.FG, 0, what=c, by_class=True, dest=dest)
    demo = st.done(PICK_SIDE, [side, -1], [dest, -1], [side, -1], side=side)
    return demo._replace(distractor=demo.distractor.at[0].set(side == 1).at[1].set(side == 0))


_SKILL_FNS = (_stow_bin, _place_box, _place_tray, _both_arms, _bin_to_box, _pick_side)


def compose(key: jax.Array, skill: jax.Array | int, comp: SkillComposer) -> SkillDemo:
    """One demo of `skill` (index into SKILLS; may be traced, so `vmap` mixes skills)."""
    branches = [functools.partial(f, comp=comp) for f in _SKILL_FNS]
    return jax.lax.switch(jnp.asarray(skill, jnp.int32), branches, key)


def compose_batch(key: jax.Array, skills, comp: SkillComposer) -> SkillDemo:
    """Demos for a batch: `skills[i]` for env i, keys split from `key`. Leading axis = batch."""
    skills = jnp.asarray(skills, jnp.int32)
    keys = jax.random.split(key, skills.shape[0])
    return jax.vmap(lambda k, s: compose(k, s, comp))(keys, skills)


# ------------------------------------------------------------------ the sentence

def _validate(tpl: Mapping, source: str) -> None:
    for k in SKILLS + ("side",):
        if k not in tpl:
            raise ConfigError(f"{source}: missing key {k!r}; expected keys {', '.join(SKILLS)}, side")
        for split in language.SPLITS:
            lst = tpl[k].get(split) if isinstance(tpl[k], Mapping) else None
            if not isinstance(lst, list) or not lst or not all(isinstance(s, str) for s in lst):
                raise ConfigError(f"{source}: {k}.{split}: expected a non-empty list of strings")
    for split in language.SPLITS:
        if len(tpl["side"][split]) != len(SIDES):
            raise ConfigError(f"{source}: side.{split}: expected {len(SIDES)} words (left, right)")
        for skill in SKILLS:
            language.check_placeholders(source, f"{skill}.{split}", tpl[skill][split], _SLOTS[skill])


@functools.lru_cache(maxsize=8)
def templates(path: Optional[str] = None) -> Mapping:
    """The skill template table: the package's `sim_mjx/data/skills.json`, or a user file with the same keys."""
    return language.load_templates(path, "data/skills.json", "skill instructions", _validate)


def _noun(cls: int, class_names: tuple[str, ...]) -> str:
    return class_names[cls].replace("_", " ")


def render(demo: SkillDemo, split: str, class_names: tuple[str, ...] = objects.CLASS_NAMES,
           path: Optional[str] = None) -> str:
    """Host side: the sentence of one (unbatched) demo from the `split` templates."""
    d = jax.tree.map(np.asarray, demo)
    p = d.program
    if split not in language.SPLITS:
        raise ConfigError(f"split: expected one of {', '.join(language.SPLITS)}, got {split!r}"
                          + did_you_mean(split, language.SPLITS))
    skill = SKILLS[int(d.skill)]
    tpl = templates(path)
    options = tpl[skill][split]
    one = _noun(int(p.in_what[0]), class_names)
    fills = {"what_one": one, "a_what": ("an " if one[0] in "aeiou" else "a ") + one, "what": language._plural(one),
             "dest": language.RECEPTACLES[int(p.in_dest[0])],
             "what_two": _noun(int(p.in_what[1]), class_names) if p.in_valid[1] else "",
             "dest_two": language.RECEPTACLES[int(p.in_dest[1])],
             "side": tpl["side"][split][max(int(d.side), 0)]}
    template = options[int(p.in_paraphrase[0]) % len(options)]
    return template.format(**{k: fills[k] for k in _SLOTS[skill]})


def instructions(demo: SkillDemo, split: str, path: Optional[str] = None) -> list[dict[str, Any]]:
    """Host side: the demo's one instruction as a dataset entry (slot 0, spoken at its program tick)."""
    d = jax.tree.map(np.asarray, demo)
    return [{"tick": int(d.program.in_tick[0]), "kind": "foreground", "text": render(demo, split, path=path),
             "slot": 0, "lang_kind": language.KINDS[streams.FG], "skill": SKILLS[int(d.skill)],
             "priority": 0, "guard_id": -1}]


# ------------------------------------------------------------------ did it work

def outcome(demo: SkillDemo, rec: oracle.TickRecord) -> dict[str, Any]:
    """Host side: what one demo's rollout achieved, read off its world facts (TickRecord [T]).

    placed: every target's object rests in its receptacle at the last tick; by_arm: each target's
    completion event came from the expected arm with the expected destination; untouched: no
    distractor was ever held or ends in a receptacle; concurrent (both_arms; True otherwise): the two
    arms' tasks overlap in time; success: all of them.
    """
    d = jax.tree.map(np.asarray, demo)
    slot_obj, contain, held = (np.asarray(getattr(rec, f)) for f in ("slot_obj", "containment", "held_by"))
    ev_valid, ev_uid, ev_dest = (np.asarray(getattr(rec, f)) for f in ("event_valid", "event_uid", "event_dest"))

    def slot_of(uid, t=-1):
        hit = np.flatnonzero(slot_obj[t] == uid)
        return int(hit[0]) if len(hit) else -1

    placed, by_arm = True, True
    for j in range(2):
        uid = int(d.target_obj[j])
        if uid < 0:
            continue
        s = slot_of(uid)
        placed &= s >= 0 and int(contain[-1, s]) == int(d.target_dest[j])
        ts, arms = np.nonzero(ev_valid & (ev_uid == uid))
        by_arm &= len(ts) == 1 and int(arms[0]) == int(d.target_arm[j]) and \
            int(ev_dest[ts[0], arms[0]]) == int(d.target_dest[j])
    untouched = True
    for e in np.flatnonzero(d.distractor & d.program.ev_valid):
        uid = int(d.program.ev_obj[e])
        ever_held = bool(((slot_obj == uid) & (held >= 0)).any())
        s = slot_of(uid)
        untouched &= s >= 0 and not ever_held and int(contain[-1, s]) == -1
    concurrent = True
    if int(d.skill) == BOTH_ARMS:
        busy = np.asarray(rec.primitive) != 0
        concurrent = bool((busy[:, 0] & busy[:, 1]).any())
    return {"skill": SKILLS[int(d.skill)], "placed": bool(placed), "by_arm": bool(by_arm),
            "untouched": bool(untouched), "concurrent": concurrent,
            "success": bool(placed and by_arm and untouched and concurrent)}
