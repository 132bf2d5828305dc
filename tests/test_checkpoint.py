"""Checkpoints: bit-exact round trips, pruning, mismatch reports, and kill -9 during a save."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from arms_jax import checkpoint as ckpt
from arms_jax.plumbing.errors import CheckpointError
from arms_jax.treepaths import named_leaves
from train.config import TrainConfig
from train.optim import make_optimizer

REPO = Path(__file__).resolve().parents[1]


def _params():
    rng = np.random.default_rng(0)
    return {
        "enc": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
                "bias": jnp.asarray(rng.normal(size=(4,)), jnp.bfloat16)},
        "head": {"w16": jnp.asarray(rng.normal(size=(2, 2)), jnp.float16),
                 "table": jnp.asarray(rng.integers(-9, 9, size=(5,)), jnp.int8),
                 "flags": jnp.asarray([True, False, True]),
                 "empty": jnp.zeros((0, 3), jnp.float32),
                 "scalar": jnp.asarray(np.float32(np.nan))},   # NaN bits survive too
        "layers": [jnp.arange(6, dtype=jnp.int32).reshape(2, 3), jnp.full((2,), -0.0, jnp.float32)],
    }


def _trees():
    params = _params()
    opt = make_optimizer(TrainConfig(frozen=("head",), ema_decay=0.9, grad_accum=2, batch_size=4))
    float_params = {"enc": {"kernel": params["enc"]["kernel"], "bias": params["enc"]["bias"].astype(jnp.float32)},
                    "head": {"w": jnp.ones((2, 2))}}
    state = opt.init(float_params)
    return {"params": params, "opt_state": state, "rng": jax.random.key(7),
            "keys": jax.random.split(jax.random.key(3, impl="rbg"), 4),
            "legacy_rng": jax.random.PRNGKey(1)}


def _bits(x):
    x = jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    return np.asarray(x).tobytes(), np.asarray(x).dtype, np.shape(x)


def _assert_same(a, b):
    la, lb = named_leaves(a), named_leaves(b)
    assert [n for n, _ in la] == [n for n, _ in lb]
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for (n, x), (_, y) in zip(la, lb):
        assert x.dtype == y.dtype, n
        assert _bits(x) == _bits(y), n


CONFIG = {"model": {"width": 8, "depth": 2}, "train": {"lr": 1e-3, "frozen": ["head"]}}


def test_round_trip_is_bit_exact(tmp_path):
    trees = _trees()
    norm = {"actions": {"q01": [-1.5, 0.1], "q99": [2.0, 3.0], "mean": [0.0, 1.0], "std": [1.0, 2.0]}}
    path = ckpt.save(tmp_path, 12, trees, config=CONFIG, norm_stats=norm, fingerprint="sha256:abc")
    assert path.name == "step_000000012" and ckpt.latest(tmp_path) == 12
    got = ckpt.restore(tmp_path, like=trees)
    assert (got.step, got.config, got.norm_stats, got.fingerprint) == (12, CONFIG, norm, "sha256:abc")
    for name in trees:
        _assert_same(got.trees[name], trees[name])
    # PRNG keys come back usable and of the same impl
    assert jax.random.key_impl(got.trees["keys"]) == jax.random.key_impl(trees["keys"])
    assert np.array_equal(jax.random.normal(got.trees["rng"], (3,)), jax.random.normal(trees["rng"], (3,)))
    # abstract templates (jax.eval_shape) work and need no arrays
    abstract = jax.eval_shape(lambda: trees)
    _assert_same(ckpt.restore(tmp_path, 12, like=abstract).trees["opt_state"], trees["opt_state"])
    # a subset of trees can be read; without a template, nested dicts come back
    only = ckpt.restore(tmp_path, like={"params": trees["params"]})
    assert set(only.trees) == {"params"}
    raw = ckpt.restore(tmp_path).trees
    assert raw["params"]["layers"]["1"].tobytes() == np.asarray(trees["params"]["layers"][1]).tobytes()
    assert raw["params"]["enc"]["bias"].dtype == ml_dtypes.bfloat16
    assert jax.dtypes.issubdtype(raw["rng"].dtype, jax.dtypes.prng_key)


def test_numpy_and_64_bit_leaves_keep_their_exact_dtype(tmp_path):
    trees = {"host": {"i64": np.arange(3, dtype=np.int64) + 2**40, "f64": np.array([np.pi]), "n": 7}}
    ckpt.save(tmp_path, 1, trees)
    got = ckpt.restore(tmp_path, like=trees).trees["host"]
    assert got["i64"].dtype == np.int64 and np.array_equal(got["i64"], trees["host"]["i64"])
    assert got["f64"].tobytes() == trees["host"]["f64"].tobytes() and int(got["n"]) == 7
    assert ckpt.restore(tmp_path).trees["host"]["i64"].dtype == np.int64


def test_arrays_file_is_standard_safetensors(tmp_path):
    from safetensors import safe_open
    trees = {"params": {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3, jnp.bfloat16)}}
    path = ckpt.save(tmp_path, 0, trees)
    with safe_open(str(path / ckpt.ARRAYS), framework="flax") as f:
        assert sorted(f.keys()) == ["params/a", "params/b"]
        assert np.array_equal(f.get_tensor("params/a"), trees["params"]["a"])
        assert f.get_tensor("params/b").dtype == jnp.bfloat16


def test_keep_prunes_oldest_and_latest_falls_back(tmp_path):
    tree = {"params": {"w": jnp.zeros(3)}}
    for s in range(1, 6):
        ckpt.save(tmp_path, s * 10, {"params": {"w": jnp.full(3, float(s))}}, keep=2)
    assert ckpt.steps(tmp_path) == [40, 50] and ckpt.latest(tmp_path) == 50
    ckpt.save(tmp_path, 50, {"params": {"w": jnp.full(3, 9.0)}}, keep=2)   # re-save a step
    assert ckpt.steps(tmp_path) == [40, 50]
    assert float(ckpt.restore(tmp_path, like=tree).trees["params"]["w"][0]) == 9.0
    ckpt.save(tmp_path, 20, {"params": {"w": jnp.full(3, 2.0)}}, keep=2)   # an older step is kept when just saved
    assert ckpt.steps(tmp_path) == [20, 50] and ckpt.latest(tmp_path) == 20
    (tmp_path / ckpt.LATEST).write_text("step_000000099\n")                 # dangling pointer
    assert ckpt.latest(tmp_path) == 50
    assert ckpt.latest(tmp_path / "nothing") is None
    with pytest.raises(CheckpointError, match="found none"):
        ckpt.restore(tmp_path / "nothing")
    with pytest.raises(CheckpointError, match=r"no checkpoint for step 7 \(have steps \[20, 50\]\)"):
        ckpt.restore(tmp_path, 7)


def test_mismatch_lists_missing_unexpected_and_shapes(tmp_path):
    saved = {"params": {"enc": {"kernel": jnp.zeros((3, 4)), "bias": jnp.zeros(4)},
                        "old_head": jnp.zeros(2)}, "rng": jax.random.key(0)}
    ckpt.save(tmp_path, 1, saved, config=CONFIG)
    other = {"params": {"enc": {"kernel": jnp.zeros((3, 8)), "bias": jnp.zeros(4, jnp.bfloat16)},
                        "new_head": jnp.zeros(2)}, "rng": jax.random.PRNGKey(0)}
    cfg = {"model": {"width": 16, "depth": 2}, "train": {"lr": 1e-3, "frozen": ["head"]}}
    with pytest.raises(CheckpointError) as e:
        ckpt.restore(tmp_path, like=other, config=cfg)
    msg = str(e.value)
    for part in ("1 missing, 1 unexpected, 3 with another shape/dtype",
                 "params/new_head float32[2]", "params/old_head float32[2]",
                 "params/enc/kernel: float32[3,4] vs float32[3,8]",
                 "params/enc/bias: float32[4] vs bfloat16[4]",
                 "rng: uint32[2] (PRNG key) vs uint32[2]",
                 "model.width: checkpoint 8, expected 16"):
        assert part in msg, (part, msg)
    assert "model.depth" not in msg
    with pytest.raises(CheckpointError, match=r"opt_state \(whole tree"):
        ckpt.restore(tmp_path, like={"opt_state": {"mu": jnp.zeros(1)}})
    with pytest.raises(CheckpointError, match="dataset fingerprint"):
        ckpt.restore(tmp_path, like={"rng": saved["rng"]}, fingerprint="other")


def test_corrupt_files_are_clear_errors(tmp_path):
    path = ckpt.save(tmp_path, 3, {"params": {"w": jnp.zeros((64,))}})
    arrays = path / ckpt.ARRAYS
    arrays.write_bytes(arrays.read_bytes()[:-10])
    with pytest.raises(CheckpointError, match="truncated"):
        ckpt.restore(tmp_path, like={"params": {"w": jnp.zeros((64,))}})
    (path / ckpt.META).write_text("{not json")
    with pytest.raises(CheckpointError, match="meta.json: expected JSON"):
        ckpt.restore(tmp_path)


WRITER = textwrap.dedent("""
    import sys, time
    import jax, jax.numpy as jnp, numpy as np
    from arms_jax import checkpoint as ckpt, tensorfile

    root, start, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]

    def tree(step):
        return {"params": {"a": np.full((512, 1024), step, np.float32),
                           "b": np.full((1024, 512), step, np.float32).astype(jnp.bfloat16),
                           "c": np.arange(200_000, dtype=np.int32) + step},
                "rng": jax.random.key(step)}

    if mode == "pause":   # stop inside the save, after the arrays are written, before any rename
        real = tensorfile.write_file
        def slow(*a, **k):
            out = real(*a, **k)
            print("IN_SAVE", flush=True)
            time.sleep(60)
            return out
        tensorfile.write_file = slow
    step = start
    while True:
        ckpt.save(root, step, tree(step), keep=2, fingerprint=f"fp{step}")
        print("SAVED", step, flush=True)
        step += 1
""")


def _check_loadable(root: Path):
    got = ckpt.restore(root)
    s = got.step
    assert got.fingerprint == f"fp{s}"
    p = got.trees["params"]
    assert np.all(p["a"] == s) and np.all(p["b"].astype(np.float32) == float(jnp.bfloat16(s)))
    assert np.array_equal(p["c"], np.arange(200_000, dtype=np.int32) + s)
    assert np.array_equal(jax.random.key_data(got.trees["rng"]), jax.random.key_data(jax.random.key(s)))
    return s


def _spawn(root: Path, start: int, mode: str):
    script = root.parent / "writer.py"
    script.write_text(WRITER)
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    return subprocess.Popen([sys.executable, str(script), str(root), str(start), mode],
                            stdout=subprocess.PIPE, text=True, env=env)


def _wait_for(proc, word: str, timeout: float = 60.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        line = proc.stdout.readline()
        if line.startswith(word):
            return line
        if not line and proc.poll() is not None:
            raise AssertionError(f"writer exited with {proc.returncode} before {word}")
    raise AssertionError(f"no {word} within {timeout}s")


def test_kill_9_during_save_leaves_previous_checkpoint(tmp_path):
    root = tmp_path / "ckpts"
    rnd = random.Random(1234)
    start, last_seen = 0, None
    # 1) deterministic: killed inside a save (arrays of the next step written, not yet renamed)
    proc = _spawn(root, start, "pause")
    _wait_for(proc, "IN_SAVE")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the very first save never completed: nothing is loadable, and that is reported clearly
    assert ckpt.latest(root) is None
    # 2) random moments, each after at least one completed save
    for _ in range(2):
        proc = _spawn(root, start, "loop")
        _wait_for(proc, "SAVED")
        time.sleep(rnd.uniform(0.0, 0.4))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        last_seen = _check_loadable(root)
        assert last_seen >= start
        start = last_seen + 1
    # 3) killed mid-save with good checkpoints present: the newest complete one still loads
    proc = _spawn(root, start, "pause")
    line = _wait_for(proc, "IN_SAVE")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert any(p.name.startswith(".tmp-") for p in root.iterdir()), "the kill must land inside the save"
    assert _check_loadable(root) == last_seen
    # the next save sweeps the dead writer's temp directory
    ckpt.save(root, start + 100, {"params": {"a": jnp.zeros(1)}}, keep=2)
    assert not any(p.name.startswith(".tmp-") for p in root.iterdir())
    assert line.strip() == "IN_SAVE"
