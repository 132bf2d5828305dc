"""Names for pytree leaves: '/'-joined key paths such as "backbone/layers/attn/q".

One naming rule is shared by the optimizer (weight-decay masks, frozen globs),
checkpoints and the safetensors export, so a glob written against a checkpoint
listing also selects the same leaves in the optimizer.

* dict key -> ``str(key)``; sequence index -> ``str(index)``; attribute
  (NamedTuple / dataclass field) -> its name.
* ``None`` leaves are empty subtrees (jax's rule) and get no name.
* A key containing '/' is refused: it would make names ambiguous.
"""
from __future__ import annotations

from typing import Any

import jax

from arms_jax.plumbing.errors import ArmsError

SEP = "/"


def _entry_name(entry: Any) -> str:
    if isinstance(entry, jax.tree_util.DictKey):
        name = str(entry.key)
    elif isinstance(entry, jax.tree_util.SequenceKey):
        name = str(entry.idx)
    elif isinstance(entry, jax.tree_util.GetAttrKey):
        name = entry.name
    elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
        name = str(entry.key)
    else:  # a custom pytree node's key type
        name = str(entry)
    if SEP in name:
        raise ArmsError(f"pytree key {name!r}: expected a key without '{SEP}' (it separates path names)")
    return name


def path_name(path: tuple) -> str:
    """The '/'-joined name of a jax key path (a tuple of key entries)."""
    return SEP.join(_entry_name(e) for e in path)


def named_leaves(tree: Any) -> list[tuple[str, Any]]:
    """[(name, leaf)] in jax's flattening order; None subtrees are skipped."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(path_name(p), leaf) for p, leaf in flat]


def map_with_names(fn, tree: Any) -> Any:
    """`tree_map` whose function also gets the leaf's name: ``fn(name, leaf)``."""
    return jax.tree_util.tree_map_with_path(lambda p, x: fn(path_name(p), x), tree)


def ancestors(name: str) -> list[str]:
    """"a/b/c" -> ["a", "a/b", "a/b/c"]: the leaf and every subtree that holds it."""
    parts = name.split(SEP)
    return [SEP.join(parts[:i]) for i in range(1, len(parts) + 1)]
