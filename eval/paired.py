"""Two rows of one evaluation compared episode by episode.

Every row runs the same seeded streams (episodes are seeded by family and index), so
whether row X beats row Y is a paired question: only the episodes where exactly one of the
two succeeded say anything about it. `compare` counts them and gives the exact two-sided
McNemar p-value (the binomial test of those discordant episodes against a fair coin), which
is far sharper than comparing two EAS rates with their independent standard errors.

    compare(ref_eas, other_eas) -> {"episodes", "ref_only", "other_only", "both", "neither", "diff", "p"}
    wilson_interval(k, n) -> (lo, hi)   one rate's 95 % interval (the error bars of the EAS plot)

`ref_eas` / `other_eas` map (family, episode) to that episode's EAS verdict, as
`eval.metrics.summarize(...)["eas_by_episode"]` gives them.
"""
from __future__ import annotations

from math import comb
from typing import Hashable, Mapping

from arms_jax.plumbing.errors import ConfigError


def mcnemar_p(ref_only: int, other_only: int) -> float:
    """Exact two-sided McNemar p-value of b = ref_only vs c = other_only discordant episodes:
    P(|X - n/2| >= |b - n/2|) for X ~ Binomial(n = b + c, 1/2); 1.0 when n = 0."""
    b, c = int(ref_only), int(other_only)
    if b < 0 or c < 0:
        raise ConfigError(f"mcnemar_p: expected counts >= 0, got {b} and {c}")
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(k + 1))
    return min(1.0, 2.0 * tail / 2.0 ** n)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate k / n (95 % at z = 1.96), as fractions in [0, 1]; it
    stays inside [0, 1] and is not degenerate at k = 0 or k = n, unlike the normal approximation.
    (0.0, 1.0) when n = 0."""
    k, n = int(successes), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ConfigError(f"wilson_interval: expected 0 <= successes <= n, got {k} of {n}")
    if n == 0:
        return 0.0, 1.0
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * (p * (1 - p) / n + z2 / (4 * n * n)) ** 0.5 / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def compare(ref: Mapping[Hashable, bool], other: Mapping[Hashable, bool]) -> dict:
    """Paired EAS comparison over the episodes both rows ran (they must be the same set).
    diff: percentage points, ref's EAS minus other's; p: `mcnemar_p` of the discordant episodes."""
    if set(ref) != set(other):
        only = sorted(set(ref) ^ set(other), key=str)[:3]
        raise ConfigError(f"paired comparison: expected both rows to have run the same episodes, "
                          f"they differ in {len(set(ref) ^ set(other))} (e.g. {only})")
    if not ref:
        raise ConfigError("paired comparison: expected at least one episode, got none")
    b = sum(bool(ref[k]) and not other[k] for k in ref)
    c = sum(bool(other[k]) and not ref[k] for k in ref)
    both = sum(bool(ref[k]) and bool(other[k]) for k in ref)
    n = len(ref)
    return {"episodes": n, "ref_only": b, "other_only": c, "both": both, "neither": n - b - c - both,
            "diff": 100.0 * (b - c) / n, "p": mcnemar_p(b, c)}


def against(results: Mapping[str, dict], ref: str) -> dict[str, dict]:
    """`compare(ref's episodes, row's)` for every other row of `results` (summarize outputs) that
    has per-episode verdicts; {} when `ref` is not among them."""
    if ref not in results or "eas_by_episode" not in results[ref]:
        return {}
    base = results[ref]["eas_by_episode"]
    return {name: compare(base, s["eas_by_episode"]) for name, s in results.items()
            if name != ref and "eas_by_episode" in s}
