"""Shared plumbing: JSONL metrics, atomic writes, run dirs, mesh helpers, section checks."""
from __future__ import annotations

import dataclasses
import math
import os

import jax
import numpy as np
import pytest

from arms_jax.plumbing import mesh, metrics_log, rundir
from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import check_section, one_of, ranged


def test_jsonl_round_trip_and_torn_line(tmp_path):
    p = tmp_path / "m.jsonl"
    with metrics_log.JsonlWriter(p) as w:
        w.write({"step": 1}, loss=np.float32(0.5), arr=np.arange(3), nan=math.nan, j=jax.numpy.asarray(2.0))
        w.write(step=2)
    with open(p, "a") as f:
        f.write('{"step": 3, "lo')  # a writer killed mid-line
    recs = list(metrics_log.read_jsonl(p))
    assert [r["step"] for r in recs] == [1, 2]
    assert recs[0]["loss"] == 0.5 and recs[0]["arr"] == [0, 1, 2] and recs[0]["nan"] is None
    assert recs[0]["j"] == 2.0 and "time" in recs[0]


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = rundir.atomic_write_text(tmp_path / "a.txt", "old")

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        rundir.atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert [f.name for f in tmp_path.iterdir()] == ["a.txt"]  # no temp file left behind


def test_new_run_dirs_are_distinct(tmp_path):
    a, b = rundir.new_run_dir(tmp_path, "x"), rundir.new_run_dir(tmp_path, "x")
    assert a != b and a.is_dir() and b.is_dir()


def test_mesh_and_batch_check():
    m = mesh.make_mesh()
    assert m.axis_names == ("data", "fsdp") and m.devices.size == jax.device_count()
    mesh.check_batch(4 * jax.device_count(), m)
    with pytest.raises(ConfigError, match="batch size: expected a positive multiple"):
        mesh.check_batch(0, m)
    with pytest.raises(ConfigError, match="fsdp: expected a divisor"):
        mesh.make_mesh(fsdp=jax.device_count() + 1)
    x = jax.device_put(np.zeros((jax.device_count() * 2, 3)), mesh.data_sharding(m))
    assert x.sharding.is_equivalent_to(mesh.data_sharding(m), 2)


@dataclasses.dataclass(frozen=True)
class _Section:
    n: int = ranged(1, lo=1, hi=10)
    p: float = ranged(0.5, lo=0.0, hi=1.0, lo_open=True)
    mode: str = one_of("a", ("a", "b"))
    sizes: tuple[int, ...] = (1, 2)

    def validate(self):
        if self.n > 5 and self.mode == "b":
            raise ConfigError("s.n: expected <= 5 when s.mode is 'b'")


@pytest.mark.parametrize("kw, needle", [
    (dict(n=0), "s.n: expected a int >= 1 and <= 10, got 0"),
    (dict(n=11), "s.n: expected a int >= 1 and <= 10, got 11"),
    (dict(p=0.0), "s.p: expected a float > 0.0 and <= 1.0"),
    (dict(mode="c"), "s.mode: expected one of 'a', 'b'"),
    (dict(sizes=(1, "x")), "s.sizes: expected"),
    (dict(n=6, mode="b"), "s.n: expected <= 5 when s.mode is 'b'"),
])
def test_check_section_errors(kw, needle):
    with pytest.raises(ConfigError) as e:
        check_section(_Section(**kw), "s")
    assert needle in str(e.value)
    check_section(_Section(), "s")  # defaults are valid


@pytest.mark.parametrize("env, want_flag", [
    ({"JAX_PLATFORMS": "cpu"}, True),
    ({"JAX_PLATFORMS": "cpu", "ARMS_CPU_FAST_COMPILE": "0"}, False),
    ({"JAX_PLATFORMS": "cuda"}, False),
    ({"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_llvm_disable_expensive_passes=false"}, False),
])
def test_fast_cpu_compile_sets_flag_before_the_backend_starts(env, want_flag):
    """A fresh process: the flag lands in XLA_FLAGS only on CPU-only runs that did not opt out,
    never overrides a user's own setting, and the CPU backend accepts it."""
    import subprocess
    import sys
    code = ("import os, jax; from arms_jax.plumbing import compile_cache as c; on = c.fast_cpu_compile(); "
            "jax.devices('cpu') if os.environ['JAX_PLATFORMS'] == 'cpu' else None; "
            "print(on, c.CPU_COMPILE_FLAG in os.environ.get('XLA_FLAGS', ''))")
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ARMS_CPU_FAST_COMPILE")}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(want_flag), str(want_flag)]
