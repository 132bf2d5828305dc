"""Several training instances of one recipe, evaluated on the same episodes: `arms compare --instances`.

One trained model is one draw: two instances of the same recipe (`arms train --seeds`, or the same
command on another card) can agree on a row's overall EAS and disagree by tens of points on one
family. Given the `episodes.jsonl` of k evaluations on the same streams (one per instance), this
module reports each row's EAS per instance, overall and per family, on the episodes every instance
ran, with the mean, sample standard deviation and range over the instances; and with a reference
row (`against`), each instance's paired difference row − reference (exact McNemar p) and whether
every instance agrees on its sign, which is what a claim like "the ablation costs ≥ 5 points" needs.

    spread(runs, rows, against=None) -> [{"row", "episodes", "eas": [k], "mean", "sd", "min", "max",
                                          "families": {F: {"eas": [k], "mean", "sd"}}, "diff": ...}]
"""
from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

from arms_jax.plumbing.errors import ConfigError
from eval.paired import compare
from eval.rollout_log import FAMILIES

Verdicts = Mapping[str, Mapping[tuple[str, int], bool]]   # compare_runs.read_verdicts of one run


def _stats(xs: Sequence[float]) -> dict:
    """mean, sample sd (0 for one value), min, max of the instances' values."""
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return {"mean": m, "sd": sd, "min": min(xs), "max": max(xs)}


def _eas(v: Mapping[tuple[str, int], bool], keys: Sequence[tuple[str, int]]) -> float:
    return 100.0 * sum(bool(v[k]) for k in keys) / len(keys)


def spread(runs: Sequence[Verdicts], rows: Optional[Sequence[str]] = None,
           against: Optional[str] = None) -> list[dict]:
    """Each row's EAS over the k instances `runs` (k >= 2) on the episodes all of them ran.

    rows: default every row all instances have (in the first run's order). against: a reference row;
    each record then has "diff" (row − against per instance, points, on those episodes), "p" (exact
    McNemar p per instance) and "same_sign" (every instance's difference has the sign of their mean,
    none zero)."""
    if len(runs) < 2:
        raise ConfigError(f"--instances: expected at least two evaluations, got {len(runs)}")
    shared = [r for r in runs[0] if all(r in run for run in runs[1:])]
    if rows is None:
        rows = shared
        if not rows:
            raise ConfigError("--instances: the evaluations share no row; name one with --row")
    for r in list(rows) + ([against] if against else []):
        missing = [i for i, run in enumerate(runs) if r not in run]
        if missing:
            raise ConfigError(f"--row: row {r!r} is missing from evaluation(s) {', '.join(str(i + 1) for i in missing)}"
                              f" (the first has {', '.join(runs[0])})")
    out = []
    for r in rows:
        names = [r] + ([against] if against and against != r else [])
        keys = sorted(set.intersection(*[set(run[n]) for run in runs for n in names]))
        if not keys:
            raise ConfigError(f"row {r!r}: the evaluations ran no episode in common")
        eas = [_eas(run[r], keys) for run in runs]
        rec = {"row": r, "episodes": len(keys), "eas": eas, **_stats(eas), "families": {}}
        for fam in FAMILIES:
            ks = [k for k in keys if k[0] == fam]
            if ks:
                fe = [_eas(run[r], ks) for run in runs]
                rec["families"][fam] = {"eas": fe, "episodes": len(ks), **_stats(fe)}
        if against and against != r:
            cs = [compare({k: run[r][k] for k in keys}, {k: run[against][k] for k in keys}) for run in runs]
            diff = [c["diff"] for c in cs]
            mean = sum(diff) / len(diff)
            rec.update(against=against, diff=diff, diff_stats=_stats(diff), p=[c["p"] for c in cs],
                       same_sign=all(d != 0 and (d > 0) == (mean > 0) for d in diff))
        out.append(rec)
    return out


def markdown(recs: Sequence[dict], labels: Sequence[str]) -> str:
    """Per row: one line per instance (EAS overall and per family), then mean ± sd and the range;
    with a reference row, a second table of the per-instance paired differences."""
    fams = [f for f in FAMILIES if any(f in r["families"] for r in recs)]
    head = ["row", "instance", "episodes", "EAS"] + fams
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in recs:
        for i, lab in enumerate(labels):
            cells = [r["row"], lab, str(r["episodes"]), f"{r['eas'][i]:.1f}"]
            cells += [f"{r['families'][f]['eas'][i]:.1f}" if f in r["families"] else "n/a" for f in fams]
            lines.append("| " + " | ".join(cells) + " |")
        cells = [r["row"], f"mean ± sd of {len(labels)}", str(r["episodes"]), f"{r['mean']:.1f} ± {r['sd']:.1f}"]
        cells += [f"{r['families'][f]['mean']:.1f} ± {r['families'][f]['sd']:.1f}" if f in r["families"] else "n/a"
                  for f in fams]
        lines.append("| " + " | ".join(f"**{c}**" if j < 2 else c for j, c in enumerate(cells)) + " |")
        cells = [r["row"], "range (max − min)", "", f"{r['max'] - r['min']:.1f}"]
        cells += [f"{r['families'][f]['max'] - r['families'][f]['min']:.1f}" if f in r["families"] else "n/a"
                  for f in fams]
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    diffs = [r for r in recs if "diff" in r]
    if diffs:
        head = ["row", "against", "episodes"] + [f"{lab}: diff (p)" for lab in labels] + ["mean ± sd", "same sign"]
        lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 3) + "---|"]
        for r in diffs:
            cells = [r["row"], r["against"], str(r["episodes"])]
            cells += [f"{d:+.1f} ({p:.2g})" for d, p in zip(r["diff"], r["p"])]
            cells += [f"{r['diff_stats']['mean']:+.1f} ± {r['diff_stats']['sd']:.1f}", "yes" if r["same_sign"] else "no"]
            lines.append("| " + " | ".join(cells) + " |")
        text += "\nEach instance's EAS of the row minus the reference row's, on the same episodes (exact McNemar p):\n\n"
        text += "\n".join(lines) + "\n"
    return text
