"""eval.paired: the exact McNemar test against scipy and a brute-force enumeration, and the report's
paired section on hand-built verdicts."""
from __future__ import annotations

import itertools
import json

import pytest
from scipy import stats

from arms_jax.plumbing.errors import ConfigError
from eval import paired, report


@pytest.mark.parametrize("b,c", [(0, 0), (5, 0), (0, 5), (14, 2), (10, 4), (6, 6), (1, 30), (40, 25)])
def test_mcnemar_p_is_scipys_binomial_test(b, c):
    want = 1.0 if b + c == 0 else stats.binomtest(b, b + c, 0.5).pvalue
    assert paired.mcnemar_p(b, c) == pytest.approx(want, rel=1e-12)


def test_mcnemar_p_by_enumerating_every_coin_sequence():
    for n in range(1, 11):
        for b in range(n + 1):
            heads = [sum(s) for s in itertools.product((0, 1), repeat=n)]
            extreme = sum(abs(h - n / 2) >= abs(b - n / 2) for h in heads) / 2 ** n
            assert paired.mcnemar_p(b, n - b) == pytest.approx(extreme, abs=1e-15)


def test_compare_counts_the_discordant_episodes():
    ref = {("A", i): v for i, v in enumerate([1, 1, 1, 0, 0, 1])}
    other = {("A", i): v for i, v in enumerate([1, 0, 0, 1, 0, 0])}
    c = paired.compare(ref, other)
    assert (c["episodes"], c["ref_only"], c["other_only"], c["both"], c["neither"]) == (6, 3, 1, 1, 1)
    assert c["diff"] == pytest.approx(100 * 2 / 6) and c["p"] == pytest.approx(0.625)
    with pytest.raises(ConfigError, match="same episodes"):
        paired.compare(ref, {**other, ("B", 0): True})
    with pytest.raises(ConfigError, match="at least one"):
        paired.compare({}, {})
    with pytest.raises(ConfigError, match="counts >= 0"):
        paired.mcnemar_p(-1, 2)


def test_report_has_the_paired_section_and_jsonl_field(tmp_path):
    eps = [("A", 0), ("A", 1), ("B", 0), ("B", 1)]
    row = lambda verdicts: {"families": {}, "overall": {m: None for m in report.METRICS},  # noqa: E731
                            "eas_by_episode": dict(zip(eps, verdicts))}
    results = {"ARMS": row([True, True, True, False]), "Base": row([False, False, True, False])}
    for r in results.values():
        r["overall"].update({f"{m}_n": 0 for m in report.METRICS})
    text = report.write_report(tmp_path, results).read_text()
    assert "ARMS against each row, episode by episode" in text
    assert "| Base | 4 | +50.0 | 2 | 0 | 1 | 0.5 |" in text
    rec = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    base = next(r for r in rec if r["row"] == "Base")
    assert base["paired_vs_ARMS"]["ref_only"] == 2 and "paired_vs_ARMS" not in rec[0]
