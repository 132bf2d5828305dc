"""AdamW, schedules, clipping, EMA, gradient accumulation and frozen subtrees, on pytrees.

    opt = make_optimizer(train_cfg)
    opt_state = opt.init(params)
    params, opt_state, stats = opt.update(grads, opt_state, params)   # jit-able

The update for one trainable leaf p with gradient g (after global-norm
clipping), update index t = step + 1 and learning rate lr = schedule(step):

    mu = b1 * mu + (1 - b1) * g
    nu = b2 * nu + (1 - b2) * g**2
    p  = p - lr * ( (mu / (1 - b1**t)) / (sqrt(nu / (1 - b2**t)) + eps)  +  wd * decay(p) * p )

Weight decay is decoupled from the gradient (AdamW) and scaled by lr, as in
optax.adamw and torch.optim.AdamW.

Weight-decay rule (`decay_mask`): a leaf decays iff it has >= 2 dims AND its
own name (the last path segment, lowercased) contains none of
``NO_DECAY_SUBSTRINGS`` ('norm', 'bias', 'embed', 'scale', 'pos_emb'). So
kernels decay; norm gains, biases, token/position embeddings, and any 1-D
vector do not. Matmul weights that sit under a module called '*_norm' (e.g.
adaRMS modulation Dense kernels) still decay: only the leaf's name counts.

Frozen subtrees (`train.frozen`, fnmatch globs over '/'-joined key paths): a
leaf is frozen when its name or the name of any subtree holding it matches a
glob ('backbone' and 'backbone/*' both freeze the whole backbone). Frozen
leaves get NO optimizer state: their mu, nu, ema and accum entries are None
(so a frozen backbone costs no moment memory), their gradients are ignored
(leave them out of the loss with stop_gradient to save the backward pass
too), they do not count in the gradient norm, and the update returns them
unchanged. A glob matching nothing is a ConfigError (a typo must not silently
train everything).

Gradient accumulation (`train.grad_accum` = k): call `update` once per
micro-batch; the gradients are summed in `accum` and every k-th call applies
one AdamW step with their mean, so k micro-batches of m samples equal one
batch of k*m samples (for a loss that is a mean over samples). The other
calls return params unchanged. Branching is `lax.cond`, so there is no host
sync and the step compiles once.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import check_section
from arms_jax.treepaths import ancestors, map_with_names, named_leaves
from train.config import TrainConfig

NO_DECAY_SUBSTRINGS: tuple[str, ...] = ("norm", "bias", "embed", "scale", "pos_emb")


class OptState(NamedTuple):
    """Optimizer state; every field a pytree (checkpointable as is).

    step:  int32 [] optimizer updates applied so far (schedule and bias correction use it).
    micro: int32 [] micro-batches summed in `accum` toward the next update (0 <= micro < k).
    mu, nu: float32 first/second moments shaped like params; None at frozen leaves.
    ema:   EMA of params (None when ema_decay == 0, and at frozen leaves).
    accum: float32 sum of micro-batch gradients (None when grad_accum == 1, and at frozen leaves).
    """
    step: jax.Array
    micro: jax.Array
    mu: Any
    nu: Any
    ema: Any
    accum: Any


# ----------------------------------------------------------------------------- schedules

def schedule_lr(step: jax.Array, *, kind: str, peak: float, warmup: int, total: int,
                final_frac: float) -> jax.Array:
    """Learning rate for the update with 0-based index `step` (float32 []).

    Warmup (all kinds): lr = peak * (step + 1) / warmup for step < warmup, so the
    first update already moves and update `warmup - 1` runs at the peak. After it,
    with p = (step - warmup) / (total - warmup) clipped to [0, 1] and
    end = peak * final_frac: 'warmup_cosine' -> end + (peak - end) * (1 + cos(pi p)) / 2;
    'linear' -> peak + (end - peak) * p; 'constant' -> peak.
    """
    step = jnp.asarray(step, jnp.float32)
    end = peak * final_frac
    warm = peak * (step + 1.0) / max(warmup, 1)
    p = jnp.clip((step - warmup) / max(total - warmup, 1), 0.0, 1.0)
    if kind == "warmup_cosine":
        after = end + (peak - end) * 0.5 * (1.0 + jnp.cos(math.pi * p))
    elif kind == "linear":
        after = peak + (end - peak) * p
    elif kind == "constant":
        after = jnp.asarray(peak, jnp.float32)
    else:
        raise ConfigError(f"train.schedule: expected one of 'warmup_cosine', 'linear', 'constant', got {kind!r}")
    return jnp.where(step < warmup, warm, after).astype(jnp.float32)


# ----------------------------------------------------------------------------- masks

def decay_mask(params: Any) -> Any:
    """Pytree of Python bools shaped like params: True where weight decay applies (rule above)."""
    def rule(name: str, leaf: Any) -> bool:
        last = name.rsplit("/", 1)[-1].lower()
        return jnp.ndim(leaf) >= 2 and not any(s in last for s in NO_DECAY_SUBSTRINGS)
    return map_with_names(rule, params)


def trainable_mask(params: Any, frozen: tuple[str, ...]) -> Any:
    """Pytree of Python bools: False where a `frozen` glob matches the leaf or a subtree holding it.

    Raises ConfigError naming a glob that matches no parameter path.
    """
    names = [n for n, _ in named_leaves(params)]
    for pattern in frozen:
        if not any(fnmatch.fnmatchcase(a, pattern) for n in names for a in ancestors(n)):
            sample = ", ".join(names[:5])
            raise ConfigError(f"train.frozen: glob {pattern!r} matches no parameter path "
                              f"(paths look like: {sample})")

    def rule(name: str, _leaf: Any) -> bool:
        return not any(fnmatch.fnmatchcase(a, p) for p in frozen for a in ancestors(name))
    return map_with_names(rule, params)


def global_norm(tree: Any) -> jax.Array:
    """sqrt(sum of squares) over every leaf of `tree` (None leaves skipped), float32 []."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


# ----------------------------------------------------------------------------- optimizer

@dataclasses.dataclass(frozen=True)
class Optimizer:
    """AdamW from a TrainConfig (hashable: usable as a static jit argument)."""
    cfg: TrainConfig

    def lr(self, step: jax.Array) -> jax.Array:
        """Learning rate of the update with 0-based index `step`."""
        c = self.cfg
        return schedule_lr(step, kind=c.schedule, peak=c.lr, warmup=c.warmup_steps,
                           total=c.steps, final_frac=c.final_lr_frac)

    def _layout(self, params: Any):
        """(treedef, flat param leaves, flat trainable bools, flat decay bools)."""
        leaves, treedef = jax.tree_util.tree_flatten(params)
        train = jax.tree_util.tree_leaves(trainable_mask(params, self.cfg.frozen))
        decay = jax.tree_util.tree_leaves(decay_mask(params))
        return treedef, leaves, train, decay

    def init(self, params: Any) -> OptState:
        """Zero moments (and an EMA copy of params when ema_decay > 0) for trainable leaves."""
        treedef, leaves, train, _ = self._layout(params)

        def zeros():
            return treedef.unflatten([jnp.zeros(jnp.shape(p), jnp.float32) if t else None
                                      for p, t in zip(leaves, train)])
        ema = None
        if self.cfg.ema_decay > 0:
            # A copy, not a view: the train step donates opt_state and params separately,
            # and XLA refuses a buffer that is both donated and passed again.
            ema = treedef.unflatten([jnp.array(p, copy=True) if t else None for p, t in zip(leaves, train)])
        return OptState(step=jnp.zeros((), jnp.int32), micro=jnp.zeros((), jnp.int32),
                        mu=zeros(), nu=zeros(), ema=ema,
                        accum=zeros() if self.cfg.grad_accum > 1 else None)

    def update(self, grads: Any, state: OptState, params: Any) -> tuple[Any, OptState, dict]:
        """One micro-batch's gradients in; (params, state, stats) out.

        grads: pytree shaped like params (entries at frozen leaves are ignored and may be None).
        stats: lr (float32, of the update applied or pending), grad_norm (float32, global norm
        of the applied mean gradient before clipping; of this micro-batch's gradient on calls
        that only accumulate), clipped (bool), applied (bool: params changed this call).
        """
        treedef, p_leaves, train, decay = self._layout(params)
        g_leaves = [g if t else None for g, t in zip(treedef.flatten_up_to(grads), train)]
        k = self.cfg.grad_accum
        if k == 1:
            return self._apply(g_leaves, state, treedef, p_leaves, train, decay)

        summed = [None if g is None else a + g.astype(jnp.float32)
                  for a, g in zip(treedef.flatten_up_to(state.accum), g_leaves)]
        micro = state.micro + 1

        def apply(_):
            mean = [None if s is None else s / k for s in summed]
            new_params, new_state, stats = self._apply(mean, state, treedef, p_leaves, train, decay)
            reset = treedef.unflatten([None if s is None else jnp.zeros_like(s) for s in summed])
            return new_params, new_state._replace(accum=reset), stats

        def hold(_):
            stats = dict(lr=self.lr(state.step), grad_norm=global_norm(g_leaves),
                         clipped=jnp.zeros((), bool), applied=jnp.zeros((), bool))
            return params, state._replace(micro=micro, accum=treedef.unflatten(summed)), stats

        return jax.lax.cond(micro == k, apply, hold, None)

    def _apply(self, g_leaves, state, treedef, p_leaves, train, decay):
        """The AdamW step itself on flat leaf lists (None = frozen)."""
        c = self.cfg
        lr = self.lr(state.step)
        t = (state.step + 1).astype(jnp.float32)
        norm = global_norm(g_leaves)
        clipped = (c.clip_norm > 0) & (norm > c.clip_norm)
        scale = jnp.where(clipped, c.clip_norm / norm, 1.0)
        bc1 = 1.0 - c.b1 ** t
        bc2 = 1.0 - c.b2 ** t
        ema_decay = ema_decay_at(c.ema_decay, t)

        mu_l = treedef.flatten_up_to(state.mu)
        nu_l = treedef.flatten_up_to(state.nu)
        ema_l = treedef.flatten_up_to(state.ema) if state.ema is not None else [None] * len(p_leaves)
        new_p, new_mu, new_nu, new_ema = [], [], [], []
        for p, g, m, v, e, tr, dec in zip(p_leaves, g_leaves, mu_l, nu_l, ema_l, train, decay):
            if not tr:
                new_p.append(p), new_mu.append(None), new_nu.append(None), new_ema.append(None)
                continue
            g = g.astype(jnp.float32) * scale
            m = c.b1 * m + (1.0 - c.b1) * g
            v = c.b2 * v + (1.0 - c.b2) * jnp.square(g)
            step_dir = (m / bc1) / (jnp.sqrt(v / bc2) + c.eps)
            p32 = p.astype(jnp.float32)
            if dec and c.weight_decay > 0:
                step_dir = step_dir + c.weight_decay * p32
            p_out = (p32 - lr * step_dir).astype(p.dtype)
            new_p.append(p_out), new_mu.append(m), new_nu.append(v)
            new_ema.append(None if e is None else
                           (ema_decay * e + (1.0 - ema_decay) * p_out).astype(e.dtype))
        new_state = OptState(
            step=state.step + 1, micro=jnp.zeros((), jnp.int32),
            mu=treedef.unflatten(new_mu), nu=treedef.unflatten(new_nu),
            ema=treedef.unflatten(new_ema) if state.ema is not None else None,
            accum=state.accum)
        stats = dict(lr=lr, grad_norm=norm, clipped=clipped, applied=jnp.ones((), bool))
        return treedef.unflatten(new_p), new_state, stats


def make_optimizer(cfg: TrainConfig) -> Optimizer:
    """The project's optimizer for a `train` config section (validated first: errors name the field)."""
    check_section(cfg, "train")
    return Optimizer(cfg)


def ema_decay_at(decay: float, t: jax.Array) -> jax.Array:
    """The EMA decay of update t (1-based): min(decay, (1 + t) / (10 + t)).

    A constant 0.999 keeps most of the initialisation for thousands of steps (55 % after
    600), so a short run's EMA (its validation weights) would be far behind its params;
    the warm-up follows the usual num_updates rule and equals `decay` from t = 9991 on
    (for 0.999)."""
    return jnp.minimum(decay, (1.0 + t) / (10.0 + t))


def ema_params(state: OptState, params: Any) -> Any:
    """The EMA parameters (frozen leaves, never averaged, taken from `params`); params if EMA is off."""
    if state.ema is None:
        return params
    treedef = jax.tree_util.tree_structure(params)
    ema = treedef.flatten_up_to(state.ema)
    return treedef.unflatten([p if e is None else e
                              for p, e in zip(jax.tree_util.tree_leaves(params), ema)])
