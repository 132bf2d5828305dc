"""`arms compare --instances`: several training instances of one recipe on the same episodes (eval.instances)."""
from __future__ import annotations

import json
import statistics

import pytest

from arms_jax.cli import main as arms_main
from arms_jax.plumbing.errors import ConfigError
from eval import compare_runs as cr
from eval import instances
from tests.test_compare_runs import _write


def _run(arms_a, arms_b, abl_a, abl_b, n=10):
    """One instance: ARMS solves the first arms_a of family A's n episodes and arms_b of B's; the ablation
    abl_a and abl_b of them (a prefix: every episode the ablation solves, ARMS solves too when it has more)."""
    return {"ARMS": {**{("A", i): i < arms_a for i in range(n)}, **{("B", i): i < arms_b for i in range(n)}},
            "w/o memory module": {**{("A", i): i < abl_a for i in range(n)}, **{("B", i): i < abl_b for i in range(n)}}}


def test_spread_is_the_instances_mean_sd_range_and_paired_differences():
    runs = [_run(8, 2, 6, 0), _run(2, 6, 1, 3), _run(5, 5, 5, 5)]
    arms, abl = instances.spread(runs, against="ARMS")
    overall = [50.0, 40.0, 50.0]                         # (8 + 2) / 20, (2 + 6) / 20, (5 + 5) / 20
    assert arms["row"] == "ARMS" and arms["episodes"] == 20 and arms["eas"] == overall
    assert arms["mean"] == pytest.approx(statistics.mean(overall)) and arms["sd"] == pytest.approx(statistics.stdev(overall))
    assert (arms["min"], arms["max"]) == (40.0, 50.0) and "diff" not in arms
    assert arms["families"]["A"]["eas"] == [80.0, 20.0, 50.0]
    assert arms["families"]["A"]["sd"] == pytest.approx(statistics.stdev([80.0, 20.0, 50.0]))
    # the ablation against ARMS: -20, -20, 0 points; the third instance is a tie, so the sign is not shared
    assert abl["diff"] == pytest.approx([-20.0, -20.0, 0.0]) and abl["same_sign"] is False
    assert abl["p"][0] == pytest.approx(2 * 0.5 ** 4) and abl["p"][2] == 1.0     # 4 discordant, all one way
    (only,) = instances.spread(runs[:2], rows=["w/o memory module"], against="ARMS")
    assert only["same_sign"] is True and only["diff_stats"]["mean"] == pytest.approx(-20.0)
    text = instances.markdown([arms, abl], ["1", "2", "3"])
    assert "| **ARMS** | **mean ± sd of 3** | 20 | 46.7 ± 5.8 | 50.0 ± 30.0 | 43.3 ± 20.8 |" in text
    assert "| w/o memory module | ARMS | 20 | -20.0 (0.12) | -20.0 (0.12) | +0.0 (1) | -13.3 ± 11.5 | no |" in text


def test_spread_uses_only_episodes_every_instance_ran_and_names_what_is_missing():
    a, b = _run(8, 2, 6, 0), _run(8, 2, 6, 0, n=5)
    (r, _) = instances.spread([a, b])
    assert r["episodes"] == 10 and r["eas"] == [70.0, 70.0]   # A 0-4 all solved, B 0-1 of 0-4
    with pytest.raises(ConfigError, match="at least two"):
        instances.spread([a])
    with pytest.raises(ConfigError, match="'MemoryVLA' is missing from evaluation\\(s\\) 1, 2"):
        instances.spread([a, b], rows=["MemoryVLA"])


def test_cli_instances_prints_writes_and_refuses_other_streams(tmp_path, capsys):
    for i, v in enumerate((_run(8, 2, 6, 0), _run(2, 6, 1, 3))):
        _write(tmp_path / f"s{i}", v, {"split": "heldout", "seed": "0"})
    runs = [str(tmp_path / "s0"), str(tmp_path / "s1")]
    assert arms_main(["compare", "--instances", *runs, "--against", "ARMS", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "| ARMS | 1 | 20 | 50.0 | 80.0 | 20.0 |" in out and "same sign" in out
    recs = [json.loads(x) for x in (tmp_path / "o" / "instances.jsonl").read_text().splitlines()]
    assert [r["row"] for r in recs] == ["ARMS", "w/o memory module"] and recs[1]["same_sign"] is True
    assert (tmp_path / "o" / "instances.md").exists()
    _write(tmp_path / "t", _run(1, 1, 1, 1), {"split": "train", "seed": "0"})
    assert arms_main(["compare", "--instances", runs[0], str(tmp_path / "t")]) == 1
    assert "ran different streams" in capsys.readouterr().err
    assert arms_main(["compare", *runs, runs[0]]) == 1                 # three runs without --instances
    assert "--instances" in capsys.readouterr().err
    assert arms_main(["compare", *runs, "--against", "ARMS"]) == 1
    assert cr.read_verdicts(runs[0])["ARMS"][("A", 0)] is True
