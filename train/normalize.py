"""Normalisation statistics (quantile, as pi0.5) computed from the dataset, and (un)normalisation.

Statistics are gathered on the host in one streaming pass over batches:

* mean / std: exact, from float64 running moments merged batch by batch
  (Chan et al.'s parallel update, so no catastrophic cancellation).
* q01 / q99: EXACT while the number of rows seen is <= `capacity` (every row is
  kept and `numpy.quantile`'s default linear interpolation is used); beyond
  that, over a uniform reservoir sample of `capacity` rows (Algorithm R), whose
  rank error is about sqrt(q (1 - q) / capacity): 3e-4 in rank for q = 0.01
  and capacity 100,000.

`NormStats` is a NamedTuple of float32 [D] arrays, so it is a pytree; the
checkpoint stores a dict of them as JSON (`stats_to_json` / `stats_from_json`,
bit-exact for float32). `normalize` / `unnormalize` are jnp functions usable
inside jit; quantile mode maps [q01, q99] to [-1, 1] as openpi does:
``(x - q01) / (q99 - q01 + 1e-6) * 2 - 1``.
"""
from __future__ import annotations

from typing import Iterable, Mapping, NamedTuple

import jax.numpy as jnp
import numpy as np

from arms_jax.plumbing.errors import DataError

QUANTILE_EPS = 1e-6   # keeps a constant dimension (q99 == q01) finite
STD_EPS = 1e-6


class NormStats(NamedTuple):
    """Per-dimension statistics of one feature, each float32 [D]."""
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray


class StatsAccumulator:
    """Streaming statistics of rows of one feature of width `dim`.

    update(batch) takes any array [..., dim] (leading axes are flattened into rows).
    """

    def __init__(self, dim: int, capacity: int = 100_000, seed: int = 0, name: str = "feature"):
        if dim < 1 or capacity < 1:
            raise DataError(f"{name}: expected dim >= 1 and capacity >= 1, got dim={dim}, capacity={capacity}")
        self.dim, self.capacity, self.name = dim, capacity, name
        self.count = 0
        self._mean = np.zeros(dim, np.float64)
        self._m2 = np.zeros(dim, np.float64)
        self._reservoir = np.empty((capacity, dim), np.float64)
        self._rng = np.random.default_rng(seed)

    def update(self, batch) -> None:
        rows = np.asarray(batch, np.float64)
        if rows.ndim == 0 or rows.shape[-1] != self.dim:
            raise DataError(f"{self.name}: expected an array [..., {self.dim}], got shape {rows.shape}")
        rows = rows.reshape(-1, self.dim)
        if not np.all(np.isfinite(rows)):
            raise DataError(f"{self.name}: expected finite values, found NaN/Inf in a batch")
        n_b = rows.shape[0]
        if n_b == 0:
            return
        # Chan's merge of (count, mean, M2) with the batch's own moments.
        mean_b = rows.mean(0)
        m2_b = ((rows - mean_b) ** 2).sum(0)
        n = self.count + n_b
        delta = mean_b - self._mean
        self._mean = self._mean + delta * (n_b / n)
        self._m2 = self._m2 + m2_b + delta ** 2 * (self.count * n_b / n)
        self._reserve(rows)
        self.count = n

    def _reserve(self, rows: np.ndarray) -> None:
        """Algorithm R, vectorised: row with global index i replaces slot randint(0, i] if < capacity."""
        start = self.count
        fill = max(0, min(self.capacity - start, rows.shape[0]))
        self._reservoir[start:start + fill] = rows[:fill]
        rest = rows[fill:]
        if len(rest) == 0:
            return
        idx = np.arange(start + fill, start + fill + len(rest))
        slots = self._rng.integers(0, idx + 1)
        keep = slots < self.capacity
        slots, rest = slots[keep], rest[keep]
        # Sequential semantics: when two rows hit one slot, the later one wins.
        _, last = np.unique(slots[::-1], return_index=True)
        last = len(slots) - 1 - last
        self._reservoir[slots[last]] = rest[last]

    @property
    def exact(self) -> bool:
        """Whether the quantiles are exact (every row seen is in the reservoir)."""
        return self.count <= self.capacity

    def finish(self) -> NormStats:
        if self.count == 0:
            raise DataError(f"{self.name}: expected at least one row to compute statistics from, got none")
        kept = self._reservoir[:min(self.count, self.capacity)]
        q01, q99 = np.quantile(kept, [0.01, 0.99], axis=0)
        std = np.sqrt(self._m2 / self.count)
        return NormStats(*(np.asarray(a, np.float32) for a in (self._mean, std, q01, q99)))


def compute_stats(batches: Iterable[Mapping[str, np.ndarray]], keys: Iterable[str],
                  capacity: int = 100_000, seed: int = 0) -> dict[str, NormStats]:
    """Stats of each feature in `keys` over an iterable of batches (dicts of arrays [..., D])."""
    keys = list(keys)
    accs: dict[str, StatsAccumulator] = {}
    for batch in batches:
        for k in keys:
            if k not in batch:
                raise DataError(f"batch: expected a feature {k!r}, got keys {sorted(batch)}")
            x = np.asarray(batch[k])
            if k not in accs:
                accs[k] = StatsAccumulator(x.shape[-1], capacity, seed, name=k)
            accs[k].update(x)
    missing = [k for k in keys if k not in accs]
    if missing:
        raise DataError(f"batches: expected at least one batch with {missing}, got none")
    return {k: a.finish() for k, a in accs.items()}


def normalize(x, stats: NormStats, mode: str = "quantile", clip: bool = False):
    """x [..., D] -> normalised [..., D]; quantile: [q01, q99] -> [-1, 1]; zscore: (x - mean) / std."""
    if mode == "quantile":
        y = (x - stats.q01) / (stats.q99 - stats.q01 + QUANTILE_EPS) * 2.0 - 1.0
        return jnp.clip(y, -1.0, 1.0) if clip else y
    if mode == "zscore":
        return (x - stats.mean) / (stats.std + STD_EPS)
    raise ValueError(f"normalize mode: expected 'quantile' or 'zscore', got {mode!r}")


def unnormalize(y, stats: NormStats, mode: str = "quantile"):
    """Inverse of `normalize` (without clipping)."""
    if mode == "quantile":
        return (y + 1.0) / 2.0 * (stats.q99 - stats.q01 + QUANTILE_EPS) + stats.q01
    if mode == "zscore":
        return y * (stats.std + STD_EPS) + stats.mean
    raise ValueError(f"unnormalize mode: expected 'quantile' or 'zscore', got {mode!r}")


def stats_to_json(stats: Mapping[str, NormStats]) -> dict:
    """{feature: {mean, std, q01, q99: [float, ...]}}: float32 -> float64 repr round-trips exactly."""
    return {k: {f: [float(v) for v in np.asarray(getattr(s, f), np.float32)] for f in NormStats._fields}
            for k, s in stats.items()}


def stats_from_json(obj: Mapping) -> dict[str, NormStats]:
    """Inverse of `stats_to_json`; raises DataError naming a malformed entry."""
    out = {}
    for k, d in obj.items():
        if not isinstance(d, Mapping) or set(d) != set(NormStats._fields):
            raise DataError(f"norm stats {k!r}: expected fields {NormStats._fields}, got {d!r:.80}")
        arrs = [np.asarray(d[f], np.float32) for f in NormStats._fields]
        if len({a.shape for a in arrs}) != 1 or arrs[0].ndim != 1:
            raise DataError(f"norm stats {k!r}: expected four equal-length vectors, got shapes "
                            f"{[a.shape for a in arrs]}")
        out[k] = NormStats(*arrs)
    return out
