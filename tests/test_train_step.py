"""The sharded train step: 8 forced host devices (data x fsdp) match 1 device, non-finite steps are
skipped, the state is donated, nothing syncs with the host, and the fsdp sharding rule."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from arms_jax.plumbing import mesh as mesh_lib
from tests.train_fixtures import make_dataset, tiny_cfg
from train import batch as B
from train import step as step_lib
from train.data import Loader
from train.loop import dataset_stats
from train import dataset as ds

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Runs the train steps on the 8-device mesh and prints the per-step losses as JSON.
_MULTI = """
import json, sys
sys.path.insert(0, {root!r})
from arms_jax.plumbing import compile_cache; compile_cache.enable({cache!r})
import jax
from tests.test_train_step import run_steps
assert jax.device_count() == 8, jax.devices()
print("RESULT" + json.dumps(run_steps({data!r}, jax.devices(), 2, 8)))
"""


def setup(data, devices, fsdp, batch, min_bytes=step_lib.FSDP_MIN_BYTES):
    """(steps, state, norm, batches) for a tiny config on `devices` with an fsdp axis of `fsdp`."""
    cfg = tiny_cfg(**{"train.batch_size": str(batch), "train.warmup_steps": "1", "train.context_dropout": "0.5"})
    mesh = mesh_lib.make_mesh(fsdp, devices)
    with Loader(data, cfg.data, batch_size=batch, seed=3) as loader:
        batches = [next(loader) for _ in range(3)]
        tables = B.make_tables(loader.vocab, cfg.policy, cfg.model, B.num_slots_of(loader.spec()))
    stats = dataset_stats(data, ds.load_index(data), 1000)
    opt = step_lib.make_optimizer(cfg.train)
    state = step_lib.init_state(B.init_params(tables, jax.random.PRNGKey(0), stats["action"]), opt)
    steps = step_lib.make_steps(cfg.model, cfg.train, tables, mesh, state, min_bytes=min_bytes)
    state = step_lib.shard_state(state, mesh, min_bytes)
    norm = step_lib.put_norm(stats, mesh)
    return steps, state, norm, batches


def run_steps(data, devices, fsdp, batch):
    """Per-step total losses and the final params' sum of squares (fsdp applied to every array)."""
    steps, state, norm, batches = setup(data, devices, fsdp, batch, min_bytes=0)
    losses = []
    for b in batches:
        state, m = steps.train(state, step_lib.put_batch(b, steps.mesh), norm)
        losses.append(float(m["total"]))
    if fsdp > 1:  # the big-axis rule really sharded something
        specs = [x.sharding.spec for x in jax.tree.leaves(state.params)]
        assert any("fsdp" in s for s in specs), specs
    sq = float(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(state.params)))
    return {"losses": losses, "param_sq": sq}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("step_data"))


@pytest.fixture(scope="module")
def one(data):
    return setup(data, jax.devices()[:1], 1, 4)


def test_eight_devices_match_one(data, tmp_path):
    """Tolerance: per-step losses within rtol 1e-5, final sum of squared params within rtol 1e-6
    (only the order of the float32 reductions differs between the meshes; measured: ~1e-7)."""
    from jax import config as jcfg
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    script = _MULTI.format(root=ROOT, cache=jcfg.jax_compilation_cache_dir, data=str(data))
    # the 8-device process compiles while this one runs the same steps on its single device
    # (its output goes to files: a full pipe would stall it until this process reads)
    out, err = tmp_path / "stdout", tmp_path / "stderr"
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.Popen([sys.executable, "-c", script], env=env, cwd=ROOT, stdout=fo, stderr=fe, text=True)
        try:
            a = run_steps(data, jax.devices()[:1], 1, 8)
            proc.wait(timeout=1200)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err.read_text()[-3000:]
    b = json.loads(out.read_text().split("RESULT", 1)[1])
    assert len(a["losses"]) == 3 and all(np.isfinite(a["losses"]))
    assert a["losses"][0] != a["losses"][2]  # training moved
    np.testing.assert_allclose(b["losses"], a["losses"], rtol=1e-5)
    np.testing.assert_allclose(b["param_sq"], a["param_sq"], rtol=1e-6)


def test_nonfinite_step_is_skipped_and_counted(one):
    steps, state, norm, batches = one
    state = jax.tree.map(jnp.copy, state)  # the fixture's state must survive donation
    before = jax.device_get(state.params)
    bad = dict(batches[0], proprio=np.full_like(batches[0]["proprio"], np.inf))
    state, m = steps.train(state, step_lib.put_batch(bad, steps.mesh), norm)
    assert not bool(m["finite"]) and int(m["skipped"]) == 1 and int(m["bad_streak"]) == 1
    assert int(m["bad_since"]) == 0 and int(state.opt_state.step) == 0
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(jax.device_get(state.params))):
        np.testing.assert_array_equal(x, y)
    state, m = steps.train(state, step_lib.put_batch(batches[1], steps.mesh), norm)
    assert bool(m["finite"]) and int(m["bad_streak"]) == 0 and int(m["skipped"]) == 1
    assert int(state.opt_state.step) == 1 and int(state.step) == 2
    moved = [not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(state.params))]
    assert sum(moved) > len(moved) // 2


def test_state_is_donated_and_the_step_never_touches_the_host(one):
    steps, state, norm, batches = one
    state = jax.tree.map(jnp.copy, state)
    dev_batch = step_lib.put_batch(batches[0], steps.mesh)
    steps.train(jax.tree.map(jnp.copy, state), dev_batch, norm)  # warm: compile outside the guard
    old_leaf = jax.tree.leaves(state.params)[0]
    with jax.transfer_guard("disallow"):
        new_state, m = steps.train(state, dev_batch, norm)
    assert old_leaf.is_deleted()
    assert np.isfinite(float(m["total"]))


def test_fsdp_rule_shards_big_arrays_on_their_largest_divisible_axis():
    big = 4 * 2 ** 20
    assert step_lib.fsdp_spec((1024, 2048), 4, 2) == P(None, "fsdp")     # 8 MiB: largest axis
    assert step_lib.fsdp_spec((2048, 1023), 4, 2) == P("fsdp")           # 1023 is odd: axis 0 is largest
    assert step_lib.fsdp_spec((1025, 1023), 4, 2) == P()                  # nothing divisible
    assert step_lib.fsdp_spec((512, 512), 4, 2) == P()                    # 1 MiB: replicated
    assert step_lib.fsdp_spec((1024, 2048), 4, 1) == P()                  # no fsdp axis
    assert step_lib.fsdp_spec((3, 1024, 1024), 4, 3) == P("fsdp")        # only axis 0 divides by 3
    assert step_lib.fsdp_spec((big,), 1, 4, min_bytes=big) == P("fsdp")


def test_compact_training_state_travels_beside_the_wheels():
    """`compact` exists so a run's whole state (fp32 params, AdamW moments, EMA) fits one GPU command's
    64 MiB carry beside the simulator's wheels (24 MiB without Warp): under 40 MB, from shapes only."""
    from arms_jax import config as config_lib
    from arms_jax.policy import Policy
    import dataclasses
    cfg = config_lib.preset("compact")
    pol = Policy(dataclasses.replace(cfg.policy, executor="flow"), cfg.model, cfg.sim.num_slots)
    q = np.zeros(14, np.float32)

    def fresh():
        p = {**pol.init_params(jax.random.PRNGKey(0)), "action_q01": q, "action_q99": q + 1}
        return step_lib.init_state(p, step_lib.make_optimizer(cfg.train))
    nbytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(jax.eval_shape(fresh)))
    n_params = sum(x.size for x in jax.tree.leaves(jax.eval_shape(lambda: pol.init_params(jax.random.PRNGKey(0)))))
    assert 15 * n_params < nbytes < 40e6, (n_params, nbytes)


def test_compile_ahead_leaves_the_first_step_nothing_to_compile(data):
    """train.step.compile_ahead's executable is the one the first real call (committed arrays) uses:
    no compile request (persistent cache or backend) happens during that call."""
    from jax import monitoring
    from jax._src import dispatch
    steps, state, norm, batches = setup(data, jax.devices()[:1], 1, 4)
    with Loader(data, tiny_cfg().data, batch_size=4, seed=3) as loader:
        spec = loader.spec()
    abstract = jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), state,
                            step_lib.state_shardings(state, steps.mesh))
    step_lib.compile_ahead(steps, abstract, spec).result()   # raises if it could not compile
    seen, on = [], [True]
    monitoring.register_event_listener(lambda name, **kw: on[0] and seen.append(name))
    monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: on[0] and name == dispatch.BACKEND_COMPILE_EVENT and seen.append(name))
    try:
        state, m = steps.train(state, step_lib.put_batch(batches[0], steps.mesh), norm)
        assert np.isfinite(float(m["total"]))
    finally:
        on[0] = False
    assert not [n for n in seen if "compil" in n], seen
