"""`arms compare`: two evaluations' rows paired on the episodes both ran (eval.compare_runs)."""
from __future__ import annotations

import json

import pytest

from arms_jax.cli import main as arms_main
from arms_jax.plumbing.errors import ConfigError, DataError
from eval import compare_runs as cr


def _write(d, verdicts, meta=None):
    """verdicts: {row: {(family, i): eas}} -> d/episodes.jsonl (+ a report.md header from meta)."""
    d.mkdir(parents=True, exist_ok=True)
    lines = [json.dumps({"time": 0.0, "row": r, "family": f, "episode": i, "eas": e, "why": []})
             for r, v in verdicts.items() for (f, i), e in v.items()]
    (d / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    if meta is not None:
        (d / "report.md").write_text("# Online evaluation (Table 2)\n" + "".join(f"* {k}: {v}\n" for k, v in meta.items())
                                     + "\n## Table 2: all families\n* seed: not a header line\n")


def test_rows_are_paired_on_the_episodes_both_ran(tmp_path):
    # A ran 8 episodes of family B, B ran the first 6 of them and 2 of family D: 6 in common, of which
    # B alone solved 5 and A alone none -> B - A = +83.3 points, exact p = 2 / 2^5
    a = {"ARMS": {("B", i): i == 5 for i in range(8)}, "MemoryVLA": {("B", i): False for i in range(8)}}
    b = {"ARMS": {**{("B", i): i < 6 for i in range(6)}, ("D", 0): True, ("D", 1): False}}
    _write(tmp_path / "a", a, {"split": "heldout", "seed": "0"})
    _write(tmp_path / "b", b, {"split": "heldout", "seed": "0"})
    va, vb = cr.read_verdicts(tmp_path / "a"), cr.read_verdicts(tmp_path / "b" / "episodes.jsonl")
    (r,) = cr.compare_runs(va, vb)                          # the one row both have
    assert (r["episodes"], r["a_only"], r["b_only"], r["both"]) == (6, 0, 5, 1)
    assert r["eas_a"] == pytest.approx(100 / 6) and r["eas_b"] == 100.0 and r["diff"] == pytest.approx(500 / 6)
    assert r["p"] == pytest.approx(2 / 32) and (r["only_in_a"], r["only_in_b"]) == (2, 2)
    assert r["eas_b_B"] == 100.0 and "eas_a_D" not in r                 # D: no episode in common
    (m,) = cr.compare_runs(va, vb, [("MemoryVLA", "ARMS")])               # a row against another's
    assert (m["a_only"], m["b_only"]) == (0, 6)
    with pytest.raises(ConfigError, match="--row-b: run B has no row 'MemoryVLA'"):
        cr.compare_runs(va, vb, [("ARMS", "MemoryVLA")])


def test_cli_writes_the_table_and_jsonl_and_refuses_other_streams(tmp_path, capsys):
    v = {"ARMS": {("A", i): i % 2 == 0 for i in range(4)}}
    _write(tmp_path / "a", v, {"split": "heldout", "seed": "0"})
    _write(tmp_path / "b", {"ARMS": {("A", i): True for i in range(4)}}, {"split": "heldout", "seed": "0"})
    assert arms_main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "| ARMS | ARMS | 4 | 50.0 | 100.0 | +50.0 | 0 | 2 | 2 |" in out
    (rec,) = [json.loads(x) for x in (tmp_path / "c" / "compare.jsonl").read_text().splitlines()]
    assert rec["b_only"] == 2 and rec["p"] == 0.5 and (tmp_path / "c" / "compare.md").exists()
    _write(tmp_path / "s1", v, {"split": "train", "seed": "0"})
    with pytest.raises(ConfigError, match="split 'heldout' vs 'train'"):
        cr.check_same_streams(tmp_path / "a", tmp_path / "s1")
    kept = tmp_path / "kept"                          # a run's files kept under a prefix
    kept.mkdir()
    (kept / "run1_episodes.jsonl").write_text((tmp_path / "s1" / "episodes.jsonl").read_text())
    (kept / "run1_report.md").write_text((tmp_path / "s1" / "report.md").read_text())
    with pytest.raises(ConfigError, match="split 'heldout' vs 'train'"):
        cr.check_same_streams(tmp_path / "a", kept / "run1_episodes.jsonl")
    assert arms_main(["compare", str(tmp_path / "a"), str(tmp_path / "s1")]) == 1
    assert "ran different streams" in capsys.readouterr().err
    assert arms_main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--row-b", "ARMS"]) == 1
    assert "--row-b" in capsys.readouterr().err


def test_bad_files_name_the_file_and_line(tmp_path):
    with pytest.raises(ConfigError, match="expected an `arms eval` output directory"):
        cr.read_verdicts(tmp_path)
    (tmp_path / "episodes.jsonl").write_text('{"row": "ARMS", "family": "A", "episode": 0, "eas": true}\n{"row": 1}\n')
    with pytest.raises(DataError, match=r"episodes.jsonl:2: expected a JSON line"):
        cr.read_verdicts(tmp_path)
    (tmp_path / "episodes.jsonl").write_text("\n")
    with pytest.raises(DataError, match="holds no episodes"):
        cr.read_verdicts(tmp_path)
