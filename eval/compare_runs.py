"""Two evaluations compared episode by episode: `arms compare A B`.

Every `arms eval` writes `episodes.jsonl` (one line per row and episode: family, index, EAS
verdict, failed clauses). Episodes are seeded by family and index, so two evaluations of the
same suite, split and seed ran the same streams whatever checkpoint they read: a row of run A
and a row of run B (the same row after more training, BC against DAgger, ...) are compared on
the episodes both ran with `eval.paired.compare` (exact McNemar test of the discordant ones).

    read_verdicts(path) -> {row: {(family, episode): eas}}
    compare_runs(a, b, pairs) -> [{"row_a", "row_b", "episodes", "eas_a", "eas_b", "diff", ...}]
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Optional, Sequence

from arms_jax.plumbing.errors import ConfigError, DataError
from eval.paired import compare
from eval.rollout_log import FAMILIES


def episodes_file(path: str | Path) -> Path:
    """`path` itself if it is a file, else `path`/episodes.jsonl (an `arms eval` output directory)."""
    p = Path(path)
    f = p if p.is_file() else p / "episodes.jsonl"
    if not f.is_file():
        raise ConfigError(f"{path}: expected an `arms eval` output directory with episodes.jsonl, or that file")
    return f


def read_verdicts(path: str | Path) -> dict[str, dict[tuple[str, int], bool]]:
    """{row: {(family, episode index): EAS verdict}} of an evaluation's episodes.jsonl."""
    f = episodes_file(path)
    out: dict[str, dict[tuple[str, int], bool]] = {}
    with open(f, encoding="utf-8") as fh:
        for i, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
                key, eas = (str(r["family"]), int(r["episode"])), bool(r["eas"])
                row = str(r["row"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise DataError(f"{f}:{i}: expected a JSON line with row, family, episode, eas, got {e!r}") from None
            out.setdefault(row, {})[key] = eas
    if not out:
        raise DataError(f"{f}: holds no episodes")
    return out


SAME_STREAMS = ("split", "seed", "ticks per episode", "instructions")


def run_meta(path: str | Path) -> dict[str, str]:
    """The header bullets of the report beside the episodes file ({} without one): report.md beside
    episodes.jsonl, X_report.md beside X_episodes.jsonl (a run's files kept under a prefix)."""
    f = episodes_file(path)
    rep = f.with_name(f.name[: -len("episodes.jsonl")] + "report.md") if f.name.endswith("episodes.jsonl") \
        else f.parent / "report.md"
    if not rep.is_file():
        return {}
    meta = {}
    for line in rep.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            break
        if line.startswith("* ") and ": " in line:
            k, v = line[2:].split(": ", 1)
            meta[k] = v
    return meta


def check_same_streams(a: str | Path, b: str | Path) -> None:
    """ConfigError unless the two evaluations ran the same streams (`SAME_STREAMS` of their reports
    agree where both reports state them): otherwise episode i of one is not episode i of the other."""
    ma, mb = run_meta(a), run_meta(b)
    differ = [f"{k} {ma[k]!r} vs {mb[k]!r}" for k in SAME_STREAMS if k in ma and k in mb and ma[k] != mb[k]]
    if differ:
        raise ConfigError(f"{a} and {b} ran different streams ({'; '.join(differ)}): "
                          f"their episodes cannot be paired")


def compare_runs(a: Mapping[str, Mapping], b: Mapping[str, Mapping],
                 pairs: Optional[Sequence[tuple[str, str]]] = None) -> list[dict]:
    """Row `row_a` of run `a` against row `row_b` of run `b` (verdicts as `read_verdicts` gives them) on
    the episodes both ran, for each pair (default: every row name both runs have, paired with itself).
    diff = EAS of b minus EAS of a in points; `a_only` / `b_only`: episodes only that side solved."""
    if pairs is None:
        pairs = [(r, r) for r in a if r in b]
        if not pairs:
            raise ConfigError(f"the two runs share no row (A: {', '.join(a)}; B: {', '.join(b)}); "
                              f"name them with --row / --row-b")
    rows = []
    for ra, rb in pairs:
        for side, run, row in (("A", a, ra), ("B", b, rb)):
            if row not in run:
                raise ConfigError(f"--row{'' if side == 'A' else '-b'}: run {side} has no row {row!r} "
                                  f"(it has {', '.join(run)})")
        common = sorted(set(a[ra]) & set(b[rb]))
        if not common:
            raise ConfigError(f"{ra!r} of A and {rb!r} of B ran no episode in common")
        va, vb = {k: a[ra][k] for k in common}, {k: b[rb][k] for k in common}
        c = compare(va, vb)
        n = len(common)
        rec = {"row_a": ra, "row_b": rb, "episodes": n, "eas_a": 100.0 * (c["ref_only"] + c["both"]) / n,
               "eas_b": 100.0 * (c["other_only"] + c["both"]) / n, "diff": -c["diff"], "a_only": c["ref_only"],
               "b_only": c["other_only"], "both": c["both"], "p": c["p"],
               "only_in_a": len(a[ra]) - n, "only_in_b": len(b[rb]) - n}
        for fam in FAMILIES:
            ks = [k for k in common if k[0] == fam]
            if ks:
                rec[f"eas_a_{fam}"] = 100.0 * sum(va[k] for k in ks) / len(ks)
                rec[f"eas_b_{fam}"] = 100.0 * sum(vb[k] for k in ks) / len(ks)
        rows.append(rec)
    return rows


def markdown(rows: Sequence[dict]) -> str:
    """The comparison as a Markdown table (one line per pair of rows)."""
    fams = [f for f in FAMILIES if any(f"eas_a_{f}" in r for r in rows)]
    head = (["row of A", "row of B", "episodes", "EAS A", "EAS B", "B − A (points)", "A only", "B only", "both",
             "exact McNemar p"] + [f"family {f}: A → B" for f in fams])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * (len(head) - 2)]
    for r in rows:
        cells = [r["row_a"], r["row_b"], str(r["episodes"]), f"{r['eas_a']:.1f}", f"{r['eas_b']:.1f}",
                 f"{r['diff']:+.1f}", str(r["a_only"]), str(r["b_only"]), str(r["both"]), f"{r['p']:.3g}"]
        cells += [f"{r[f'eas_a_{f}']:.1f} → {r[f'eas_b_{f}']:.1f}" if f"eas_a_{f}" in r else "n/a" for f in fams]
        lines.append("| " + " | ".join(cells) + " |")
    skipped = [r for r in rows if r["only_in_a"] or r["only_in_b"]]
    note = "".join(f"\n{r['row_a']} / {r['row_b']}: {r['only_in_a']} episodes only in A, {r['only_in_b']} only "
                   f"in B, not compared" for r in skipped)
    return "\n".join(lines) + "\n" + (note + "\n" if note else "")
