"""Evaluation suites end to end (the long-stream suite; table2 runs in the demo and CLI tests)."""
from __future__ import annotations

import json

import pytest

from arms_jax import config as config_lib
from arms_jax.plumbing.errors import ConfigError
from eval import suites


@pytest.mark.slow
def test_long_suite_spreads_events_over_the_stream_and_reports_retention(tmp_path):
    """Oracle only, family A, the shortest stream the expert's skills fit (5 x 225 ticks): the
    composer spaces the family's skills over the whole stream and long.md reports retention = EAS."""
    cfg = config_lib.override(config_lib.preset("tiny"), {"sim.num_envs": "1", "eval.episodes_per_family": "1",
                                                          "stream.ticks": "1125", "stream.skill_ticks": "225"})
    path = suites.run_long(tmp_path, minutes=0.375, families=("A",), cli_cfg=cfg)   # 1125 ticks
    text = path.read_text()
    assert "stream minutes: 0.38" in text and "skill_ticks: 225" in text
    recs = [json.loads(line) for line in (tmp_path / "long_metrics.jsonl").read_text().splitlines()]
    over = next(r for r in recs if r["family"] == "overall")
    assert over["row"] == "Oracle / Human" and over["retention"] == over["EAS"]
    assert (tmp_path / "logs" / "oracle_human.jsonl").exists()


def test_long_suite_rejects_a_stream_shorter_than_the_standard_one(tmp_path):
    """--minutes below stream.ticks is a config error naming the flag, before anything is built."""
    cfg = config_lib.preset("tiny")
    with pytest.raises(ConfigError, match="--minutes: a long stream must be at least stream.ticks = 1300"):
        suites.run_long(tmp_path, minutes=0.2, cli_cfg=cfg)


def test_table2_resume_reads_complete_rows_back_instead_of_running_them(tmp_path):
    """Logs already holding exactly the planned episodes are read back (no rollout, no checkpoint
    read); a log file with other episodes is refused with a warning (the row would run again)."""
    from eval.rollout_log import ForegroundTask, write_jsonl
    from rollout_scenes import BOX, LEFT, Scene

    fg = ForegroundTask(((1, BOX),), 0)
    logs = [Scene(1000).stow(LEFT, 1, 50, 150, BOX, 152).move_arm(LEFT, 40, 160).log("A", foreground=fg, episode=i)
            for i in range(2)]
    (tmp_path / "logs").mkdir()
    write_jsonl(tmp_path / "logs" / "oracle_human.jsonl", logs)
    cfg = config_lib.override(config_lib.preset("tiny"), {"stream.skill_ticks": "200"})
    path = suites.run_table2(tmp_path, episodes=2, families=("A",), ticks=1000, video=False, cli_cfg=cfg,
                             resume=True)
    text = path.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Oracle / Human |"))
    assert row.rstrip().endswith("| 100.0 |") and "read_back" in text          # EAS 100, from the logs
    with pytest.warns(RuntimeWarning, match="holds other episodes"):
        assert suites.reusable_logs(tmp_path, suites.baselines.ORACLE, ("A",), 3, 1000) is None
    with pytest.warns(RuntimeWarning, match="holds other episodes"):
        assert suites.reusable_logs(tmp_path, suites.baselines.ORACLE, ("A",), 2, 1300) is None
    assert suites.reusable_logs(tmp_path, "ARMS", ("A",), 2, 1000) is None          # no file: the row runs
