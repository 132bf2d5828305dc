"""Runs end to end: `arms train` on a synthetic dataset, exact resume, NaN handling, kill -9 while saving."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from arms_jax import checkpoint
from arms_jax.cli import main as arms_main
from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.metrics_log import read_jsonl
from tests.train_fixtures import DATA, make_dataset, tiny_cfg
from train import loop


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train_data"))


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]


def test_cli_trains_end_to_end(data, tmp_path):
    run = tmp_path / "run"
    settings = {**DATA, "train.batch_size": "4", "train.eval_every": "2",
                "train.eval_batches": "1", "train.checkpoint_every": "2", "train.log_every": "1",
                "train.warmup_steps": "2"}
    overrides = [f"--{k}={v}" for k, v in settings.items()]
    rc = arms_main(["train", "--preset", "tiny", "--data", str(data), "--steps", "6", "--out", str(run),
                    "--no-progress", *overrides])
    assert rc == 0
    recs = list(read_jsonl(run / "metrics.jsonl"))
    train = [r for r in recs if r["split"] == "train"]
    val = [r for r in recs if r["split"] == "val"]
    assert [r["step"] for r in train] == [1, 2, 3, 4, 5, 6] and [r["step"] for r in val] == [2, 4, 6]
    for r in train:
        for k in ("total", "flow", "gate", "primitive", "collision", "mode", "slot", "dest", "lr", "steps_per_s"):
            assert np.isfinite(r[k]), (k, r)
    assert max(r["slot"] for r in train) > 0 and train[0]["mode"] > 0  # the fixture's labels supervise them
    assert checkpoint.steps(run / "checkpoints") == [2, 4, 6]
    ck = checkpoint.restore(run / "checkpoints")
    assert ck.config["train"]["steps"] == 6 and set(ck.norm_stats) == {"action", "proprio"}
    assert ck.fingerprint and ck.trees["state"]["step"] == 6
    # Statistics stored with the checkpoint are the dataset's quantiles (q01 < q99 per joint).
    q = ck.norm_stats["action"]
    assert all(a < b for a, b in zip(q["q01"], q["q99"]))
    # A second fresh run into the same directory is refused (it would overwrite the checkpoints).
    assert arms_main(["train", "--preset", "tiny", "--data", str(data), "--steps", "6", "--out", str(run),
                      "--no-progress", *overrides]) == 1


@pytest.fixture(scope="module")
def straight(data, tmp_path_factory):
    """One uninterrupted 6-step run (eval every 3 steps): what every interrupted run must equal."""
    return loop.train(tiny_cfg(**{"train.eval_every": "3"}), data, tmp_path_factory.mktemp("straight") / "run",
                      progress=False)


def test_resume_is_bit_exact(data, tmp_path, straight):
    cfg = tiny_cfg(**{"train.eval_every": "3"})
    first = loop.train(cfg, data, tmp_path / "split", stop_at=3, progress=False)  # stops mid-segment
    assert first.step == 3 and checkpoint.latest(tmp_path / "split" / "checkpoints") == 3
    second = loop.train(cfg, data, tmp_path / "split", resume=True, progress=False)
    assert second.step == 6
    a, b = _leaves(straight.state), _leaves(second.state)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # The resumed run's metrics continue the interrupted one without duplicates.
    steps = [r["step"] for r in read_jsonl(tmp_path / "split" / "metrics.jsonl") if r["split"] == "train"]
    assert steps == list(range(1, 7))


def test_time_limit_ends_a_segment_that_resumes_exactly(data, tmp_path, straight):
    cfg = tiny_cfg(**{"train.eval_every": "3"})
    # A limit already spent after the first step: that step ends the segment, with a checkpoint.
    first = loop.train(cfg, data, tmp_path / "seg", time_limit=1e-6, progress=False)
    assert first.step == 1 and checkpoint.latest(tmp_path / "seg" / "checkpoints") == 1
    assert first.last_val is not None                 # the segment's end is validated like a run's end
    second = loop.train(cfg, data, tmp_path / "seg", resume=True, progress=False)
    assert second.step == 6
    for x, y in zip(_leaves(straight.state), _leaves(second.state)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ConfigError, match="--time-limit"):
        loop.train(cfg, data, tmp_path / "bad", time_limit=0, progress=False)


def test_resume_refuses_a_changed_config(data, tmp_path):
    loop.train(tiny_cfg(), data, tmp_path / "r", stop_at=2, progress=False)
    with pytest.raises(ConfigError, match="train.lr"):
        loop.train(tiny_cfg(**{"train.lr": "0.5"}), data, tmp_path / "r", resume=True, progress=False)


def test_nan_steps_are_skipped_then_stop_the_run(data, tmp_path):
    cfg = tiny_cfg(**{"train.nan_patience": "2", "train.eval_every": "10"})

    def poison(k, batch):
        if k == 1 or k >= 3:  # one isolated bad step (2), then bad from step 4 on
            batch = dict(batch, action=np.full_like(batch["action"], np.nan))
        return batch

    with pytest.raises(loop.NonFiniteLossError) as e:
        loop.train(cfg, data, tmp_path / "nan", batch_hook=poison, progress=False)
    msg = str(e.value)
    assert "steps 4..5" in msg and "step_000000004" in msg  # saved at step 4, params of step 3
    recs = [r for r in read_jsonl(tmp_path / "nan" / "metrics.jsonl") if r["split"] == "train"]
    assert [r["skipped"] for r in recs] == [0, 1, 1, 2]
    # The skipped step left the params as they were: step 2's checkpoint equals step 1's params
    # moved by one update only, i.e. the state counted 1 applied update at step 2.
    ck = checkpoint.restore(tmp_path / "nan" / "checkpoints", 2)
    assert int(ck.trees["state"]["opt_state"]["step"]) == 1 and int(ck.trees["state"]["skipped"]) == 1


_KILL_SCRIPT = """
import sys, os
sys.path.insert(0, {root!r})
os.environ["JAX_PLATFORMS"] = "cpu"
from arms_jax.plumbing import compile_cache; compile_cache.enable({cache!r})
from arms_jax import checkpoint
from tests.train_fixtures import tiny_cfg
from train import loop
real_save = checkpoint.save
def slow_save(directory, step, trees, **kw):
    if step == 4:  # the second save: announce it, then hang inside the write
        import arms_jax.tensorfile as tf
        real_write = tf.write_file
        def hang(path, arrays):
            real_write(path, arrays)
            print("SAVING", flush=True)
            import time; time.sleep(60)
        tf.write_file = hang
    return real_save(directory, step, trees, **kw)
checkpoint.save = slow_save
loop.train(tiny_cfg(**{{"train.eval_every": "10"}}), {data!r}, {run!r}, progress=False)
"""


@pytest.mark.slow  # a second process compiles the step again (~40 s on 2 loaded cores)
def test_kill_during_save_leaves_previous_checkpoint(data, tmp_path):
    run = tmp_path / "killed"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    from jax import config as jcfg
    script = _KILL_SCRIPT.format(root=root, cache=jcfg.jax_compilation_cache_dir, data=str(data), run=str(run))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=root)
    try:
        deadline = time.time() + 600
        line = ""
        while time.time() < deadline and "SAVING" not in line:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "SAVING" in line, "the run never reached its second save"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    ckdir = run / "checkpoints"
    assert checkpoint.latest(ckdir) == 2
    ck = checkpoint.restore(ckdir)
    assert ck.step == 2 and int(ck.trees["state"]["step"]) == 2
    # And the run resumes from it to completion.
    res = loop.train(tiny_cfg(**{"train.eval_every": "10"}), data, run, resume=True, progress=False)
    assert res.step == 6 and checkpoint.latest(ckdir) == 6
