"""Instructions of the ARMS streams: structured ints in the program, text at the edge.

An instruction is a small record of ints (`Instr`): its kind, what it is about
(an object class or a category), a destination receptacle, an ordinal, an arm,
a priority tier and a paraphrase index. Streams carry these ints; `render`
turns one into text from templates with a `train` split and a held-out
paraphrase split that training never sees (`sim_mjx/data/instructions.json`,
replaceable by a user file with the same keys).

Priority tiers are spoken: tier 0 has no urgency phrase, 1 "when you are
free", 2 "right away"; a larger tier is served first (family D).
"""
from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources
from pathlib import Path
from typing import Mapping, Optional

from arms_jax.plumbing.errors import ConfigError, did_you_mean

KINDS = ("foreground", "guard", "recall_ordinal", "recall_class", "recall_arm", "relocate")
SPLITS = ("train", "heldout")
RECEPTACLES = ("bin", "box", "tray")
ORDINALS = ("first", "second", "last")
ARMS = ("left", "right")
PRIORITY_TIERS = 3
_SLOTS = {"foreground": ("what", "what_one", "dest"), "guard": ("what_one", "a_what", "dest", "urgency"),
          "recall_ordinal": ("ordinal", "dest"), "recall_class": ("ordinal", "what", "what_one", "dest"),
          "recall_arm": ("arm", "dest"), "relocate": ("what_one", "dest")}


@dataclasses.dataclass(frozen=True)
class Instr:
    """One instruction as ints. `what` is a class id if `by_class` else a category id (-1: unused)."""
    kind: int
    what: int = -1
    by_class: bool = True
    dest: int = 0
    ordinal: int = -1
    arm: int = -1
    priority: int = 0
    paraphrase: int = 0


def _validate(tpl: Mapping, source: str) -> None:
    for k in KINDS + ("urgency", "ordinal", "arm"):
        if k not in tpl:
            raise ConfigError(f"{source}: missing key {k!r}; expected keys {', '.join(KINDS)}, urgency, ordinal, arm")
        for split in SPLITS:
            lst = tpl[k].get(split) if isinstance(tpl[k], Mapping) else None
            if not isinstance(lst, list) or not lst or not all(isinstance(s, str) for s in lst):
                raise ConfigError(f"{source}: {k}.{split}: expected a non-empty list of strings")
    for split in SPLITS:
        if len(tpl["urgency"][split]) != PRIORITY_TIERS:
            raise ConfigError(f"{source}: urgency.{split}: expected {PRIORITY_TIERS} phrases (one per tier)")
        for k, names in (("ordinal", ORDINALS), ("arm", ARMS)):
            if len(tpl[k][split]) != len(names):
                raise ConfigError(f"{source}: {k}.{split}: expected {len(names)} words")
    for kind in KINDS:
        for split in SPLITS:
            check_placeholders(source, f"{kind}.{split}", tpl[kind][split], _SLOTS[kind])


def check_placeholders(source: str, where: str, texts, slots) -> None:
    """Every template in `texts` uses only placeholders from `slots` (else a ConfigError naming the
    file, the key and the template)."""
    for t in texts:
        try:
            t.format(**{s: "x" for s in slots})
        except (KeyError, IndexError, ValueError) as e:
            raise ConfigError(f"{source}: {where}: template {t!r} uses an unknown placeholder "
                              f"{e}; expected only {{{'}, {'.join(slots)}}}") from None


def load_templates(path: Optional[str], package_file: str, field: str, validate) -> Mapping:
    """A template table: the package's `sim_mjx/<package_file>`, or the user file `path` (`field`
    names the setting in a missing-file error), parsed and checked by validate(tpl, source)."""
    if path is None:
        text = resources.files("sim_mjx").joinpath(package_file).read_text()
        source = f"sim_mjx/{package_file}"
    else:
        p = Path(path)
        if not p.exists():
            raise ConfigError(f"{field}: file {p} not found")
        text, source = p.read_text(), str(p)
    try:
        tpl = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: does not parse as JSON: {e}") from None
    validate(tpl, source)
    return tpl


@functools.lru_cache(maxsize=8)
def templates(path: Optional[str] = None) -> Mapping:
    """The template table: the package's default, or a user file with the same keys."""
    return load_templates(path, "data/instructions.json", "stream.instructions", _validate)


def num_paraphrases(kind: int, split: str, path: Optional[str] = None) -> int:
    """How many templates `kind` has in `split`."""
    return len(templates(path)[KINDS[kind]][_split(split)])


def _split(split: str) -> str:
    if split not in SPLITS:
        raise ConfigError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}" + did_you_mean(split, SPLITS))
    return split


def _plural(noun: str) -> str:
    if noun.endswith(("s", "x", "ch", "sh")):
        return noun + "es"
    if noun.endswith("y") and noun[-2:-1] not in "aeiou":
        return noun[:-1] + "ies"
    return noun + "s"


def render(instr: Instr, split: str, class_names: tuple[str, ...], categories: tuple[str, ...],
           path: Optional[str] = None) -> str:
    """The text of `instr` from the `split` templates (paraphrase index taken modulo their count)."""
    tpl = templates(path)
    split = _split(split)
    kind = KINDS[instr.kind]
    options = tpl[kind][split]
    template = options[instr.paraphrase % len(options)]
    if instr.what >= 0:
        one = (class_names if instr.by_class else categories)[instr.what].replace("_", " ")
    else:
        one = "item"
    fills = {
        "what": _plural(one), "what_one": one, "a_what": ("an " if one[0] in "aeiou" else "a ") + one, "dest": RECEPTACLES[instr.dest],
        "ordinal": tpl["ordinal"][split][max(instr.ordinal, 0)],
        "arm": tpl["arm"][split][max(instr.arm, 0)],
        "urgency": tpl["urgency"][split][instr.priority],
    }
    return template.format(**{k: fills[k] for k in _SLOTS[kind]})
