"""The jitted, sharded train step (and the matching evaluation step).

    mesh = mesh_lib.make_mesh(train_cfg.fsdp)
    steps = make_steps(model_cfg, train_cfg, tables, mesh, state_shape)
    state = shard_state(init_state(B.init_params(tables, key, stats["action"]), make_optimizer(train_cfg)), mesh)
    state, metrics = steps.train(state, put_batch(batch, mesh), norm)  # norm: replicated NormStats

One function over a `jax.sharding.Mesh` with axes ('data', 'fsdp'): the batch's
leading axis is split over every device; parameters (and their optimizer
moments and EMA) of at least `FSDP_MIN_BYTES` are split over 'fsdp' on their
largest axis divisible by its size (openpi's rule), everything else is
replicated. XLA inserts the collectives, so the same code runs on one CPU
device, on 8 forced host devices and on GPUs. The state is donated
(`donate_argnums`), and nothing inside talks to the host.

The train step augments the head camera's images when `train.augment` is on
(train/augment.py, one key per sample from the step's key); `evaluate` never does.

Several models at once (`make_steps(..., switches=<Switches [M]>)`): models that
differ only in their ablation switches (e.g. Table 2's baselines and ARMS) are
vmapped over a leading model axis of the state, on the same batch, key and
augmentation, so "same data, same budget" holds to the sample, in one compile.

A step whose loss or gradient norm is not finite leaves params and optimizer
state unchanged and counts itself in `skipped`; `bad_streak` counts such steps
in a row and `bad_since` is the step that began the streak, so the loop can
stop after `train.nan_patience` of them reading only a few scalars.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from arms_jax.plumbing import mesh as mesh_lib
from arms_jax.plumbing.errors import ConfigError
from arms_jax.policy import Switches, canonical_config
from models.config import ModelConfig
from train import augment
from train import batch as B
from train import loss as loss_lib
from train import normalize, optim

FSDP_MIN_BYTES = 4 * 2 ** 20
AUGMENT_STREAM = 0x417567   # fold_in constant: the augmentation's key of a step


class TrainState(NamedTuple):
    """Everything the step updates. step: int32 [] micro-steps done (the optimizer counts updates);
    skipped, bad_streak, bad_since: int32 [] (see module docstring)."""
    params: Any
    opt_state: optim.OptState
    step: jax.Array
    skipped: jax.Array
    bad_streak: jax.Array
    bad_since: jax.Array


def fsdp_spec(shape: tuple[int, ...], itemsize: int, fsdp: int, min_bytes: int = FSDP_MIN_BYTES) -> P:
    """PartitionSpec of one array: its largest axis divisible by `fsdp` on 'fsdp' if the array is
    at least `min_bytes` (and fsdp > 1); replicated otherwise."""
    if fsdp <= 1 or not shape or int(np.prod(shape)) * itemsize < min_bytes:
        return P()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp == 0:
            return P(*([None] * axis + ["fsdp"]))
    return P()


def state_shardings(state_shape: Any, mesh: Mesh, min_bytes: int = FSDP_MIN_BYTES) -> Any:
    """NamedShardings shaped like a TrainState (of arrays or ShapeDtypeStructs)."""
    fsdp = mesh.shape["fsdp"]

    def one(x):
        return NamedSharding(mesh, fsdp_spec(tuple(x.shape), np.dtype(x.dtype).itemsize, fsdp, min_bytes))
    return jax.tree.map(one, state_shape)


def init_state(params: Any, opt: optim.Optimizer) -> TrainState:
    """A fresh TrainState (unsharded; `shard_state` places it)."""
    z = lambda: jnp.zeros((), jnp.int32)  # noqa: E731  (distinct buffers: the state is donated leaf by leaf)
    return TrainState(params=params, opt_state=opt.init(params), step=z(), skipped=z(), bad_streak=z(),
                      bad_since=jnp.full((), -1, jnp.int32))


def shard_state(state: TrainState, mesh: Mesh, min_bytes: int = FSDP_MIN_BYTES) -> TrainState:
    """Place a TrainState on the mesh (fsdp rule for big arrays)."""
    return jax.device_put(state, state_shardings(state, mesh, min_bytes))


def put_batch(batch: dict, mesh: Mesh) -> dict:
    """Host batch (numpy, leading axis B) -> device arrays split over the mesh on the batch axis."""
    sharding = mesh_lib.data_sharding(mesh)
    n = batch["valid"].shape[0]
    mesh_lib.check_batch(n, mesh, "train.batch_size (per micro-batch)")
    return jax.device_put(batch, sharding)


def put_norm(norm: dict, mesh: Mesh) -> dict:
    """NormStats (numpy) -> replicated float32 device arrays."""
    rep = mesh_lib.replicated(mesh)
    return {k: jax.device_put(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), v), rep) for k, v in norm.items()}


def compile_ahead(steps: "Steps", state: Any, spec: dict) -> Any:
    """Compile `steps.train` for abstract inputs (`state`: the TrainState as ShapeDtypeStructs with
    their shardings, the source's batch `spec()`, replicated NormStats of train.batch.NORM_KEYS) on a
    background thread; returns its Future.

    The compile then overlaps what the caller does next, e.g. a live source's first pool (the
    oracle's own compile and rollout; `train.loop` does this on accelerators only). The first real call, with
    committed arrays of the same shapes and shardings, finds the executable. Anything that differs
    only means that call compiles as it would have; so the Future's exception is for callers that
    want it, not an error of the run."""
    import concurrent.futures as cf
    data, rep = mesh_lib.data_sharding(steps.mesh), mesh_lib.replicated(steps.mesh)

    def abstract(tree, sharding):
        return jax.tree.map(lambda sh: jax.ShapeDtypeStruct(sh[0], sh[1], sharding=sharding), tree,
                            is_leaf=lambda x: isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], tuple))

    batch = abstract(spec, data)
    dim = {k: spec[k][0][-1] for k in B.NORM_KEYS}
    norm = {k: normalize.NormStats(*(jax.ShapeDtypeStruct((dim[k],), jnp.float32, sharding=rep)
                                     for _ in normalize.NormStats._fields)) for k in B.NORM_KEYS}
    pool = cf.ThreadPoolExecutor(1, thread_name_prefix="arms-compile-ahead")
    fut = pool.submit(lambda: steps.train.lower(state, batch, norm).compile())
    pool.shutdown(wait=False)
    return fut


def _select(ok: jax.Array, new: Any, old: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)


@dataclasses.dataclass(frozen=True)
class Steps:
    """The compiled functions: train(state, batch, norm) -> (state, metrics);
    evaluate(params, batch, norm, key) -> {term: (loss sum, weight sum)} and "samples" (for pooling
    over batches: train.loss.pooled)."""
    train: Callable
    evaluate: Callable
    mesh: Mesh


def make_optimizer(tcfg: Any) -> optim.Optimizer:
    """The run's optimizer: `train` settings with the policy's dataset constants (train.batch.FROZEN)
    always frozen. Use it for `init_state` too, so the optimizer state has the same shape."""
    frozen = tuple(dict.fromkeys(tuple(tcfg.frozen) + B.FROZEN))
    return optim.make_optimizer(dataclasses.replace(tcfg, frozen=frozen))


def stack_states(states: list) -> Any:
    """Several models' TrainStates (or any same-shaped trees) -> one tree with a leading model axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def model_axis(policies: list) -> tuple[Switches, Any]:
    """Several models trained at once as one Policy: their PolicyConfigs [M] -> (Switches [M], the
    canonical config with the switched fields at their defaults). Each model's ablations become data."""
    return stack_states([Switches.of(pc) for pc in policies]), canonical_config(policies[0])


def unstack_state(state: Any, i: int) -> Any:
    """Model `i` of a tree with a leading model axis (`stack_states`)."""
    return jax.tree.map(lambda x: x[i], state)


def make_steps(mcfg: ModelConfig, tcfg: Any, tables: B.Tables, mesh: Mesh, state_shape: TrainState,
               min_bytes: int = FSDP_MIN_BYTES, switches: Optional[Switches] = None) -> Steps:
    """Jit the train and eval steps for these configs on `mesh` (state_shape: a TrainState of
    arrays or ShapeDtypeStructs, for the shardings; its params are the policy's tree).

    switches: a Switches with a leading model axis [M] to train M models at once, each with its own
    ablations (memory mode, embodied state): the state (and `evaluate`'s params) then carries that
    axis on every leaf (`stack_states`), every model gets the same batch, key and augmentation
    (same data, flow noise and dropout), and every metric is [M]. The models share one program, so
    they must differ only in the switched fields (`arms_jax.policy.canonical_config`)."""
    if tables.policy.model_cfg != mcfg:
        raise ConfigError("model: the tables' policy was made for another model config")
    if switches is not None and mesh.shape["fsdp"] > 1:
        raise ConfigError(f"train.fsdp: expected 1 when several models train at once, got {mesh.shape['fsdp']}")
    opt = make_optimizer(tcfg)
    weights = loss_lib.weights_of(tcfg)
    base_key = jax.random.PRNGKey(tcfg.seed)
    s_shard = state_shardings(state_shape, mesh, min_bytes)
    d_shard, rep = mesh_lib.data_sharding(mesh), mesh_lib.replicated(mesh)

    def train_one(state: TrainState, batch: dict, norm: dict, sw: Optional[Switches]) -> tuple[TrainState, dict]:
        # The key of micro-step k is a pure function of (seed, k): resuming replays it exactly.
        key = jax.random.fold_in(base_key, state.step)
        # Augmentation draws from its own stream of the step key, so switching it on leaves the
        # flow noise and dropout of every step as they were.
        batch = augment.augment_batch(tcfg, jax.random.fold_in(key, AUGMENT_STREAM), batch)
        grad_fn = jax.value_and_grad(loss_lib.batch_loss, has_aux=True)
        (loss, metrics), grads = grad_fn(state.params, tables, weights, key, batch, norm, tcfg.context_dropout, sw,
                                         tcfg.pointer_begin_weight)
        params, opt_state, stats = opt.update(grads, state.opt_state, state.params)
        ok = jnp.isfinite(loss) & jnp.isfinite(stats["grad_norm"])
        params, opt_state = _select(ok, (params, opt_state), (state.params, state.opt_state))
        streak = jnp.where(ok, 0, state.bad_streak + 1)
        new = TrainState(params=params, opt_state=opt_state, step=state.step + 1,
                         skipped=state.skipped + (~ok).astype(jnp.int32), bad_streak=streak,
                         bad_since=jnp.where(ok, -1, jnp.where(state.bad_streak == 0, state.step, state.bad_since)))
        # Counters are returned as metrics too: the state itself is donated to the next step.
        metrics = dict(metrics, lr=stats["lr"], grad_norm=stats["grad_norm"], finite=ok,
                       applied=stats["applied"] & ok, skipped=new.skipped, bad_streak=new.bad_streak,
                       bad_since=new.bad_since)
        return new, metrics

    def evaluate_one(params: Any, batch: dict, norm: dict, key: jax.Array, sw: Optional[Switches]) -> dict:
        return loss_lib.batch_terms(params, tables, key, batch, norm, 0.0, sw) | {
            "samples": batch["valid"].astype(jnp.float32).sum()}

    if switches is None:
        train = lambda state, batch, norm: train_one(state, batch, norm, None)  # noqa: E731
        evaluate = lambda params, batch, norm, key: evaluate_one(params, batch, norm, key, None)  # noqa: E731
    else:
        def train(state, batch, norm):
            return jax.vmap(train_one, in_axes=(0, None, None, 0))(state, batch, norm, switches)

        def evaluate(params, batch, norm, key):
            return jax.vmap(evaluate_one, in_axes=(0, None, None, None, 0))(params, batch, norm, key, switches)

    train_j = jax.jit(train, in_shardings=(s_shard, d_shard, rep), out_shardings=(s_shard, rep),
                      donate_argnums=(0,))
    eval_j = jax.jit(evaluate, in_shardings=(s_shard.params, d_shard, rep, rep), out_shardings=rep)
    return Steps(train=train_j, evaluate=eval_j, mesh=mesh)
