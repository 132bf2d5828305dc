"""A C-backed batched env: B MuJoCo C worlds stepped by `mujoco.rollout`, behind DualArmEnv's interface.

On a CPU the MJX step is the slow part of a rollout; MuJoCo C steps the same
MJCF several times faster per core. `CpuDualArmEnv` keeps the brax-style API of
`sim_mjx.env.DualArmEnv`, but for a whole batch at once (host NumPy arrays,
leading axis B): `reset(rng) -> State`, `step(state, action [B,14]) -> State`,
`place_object` / `remove_object`, observation {"proprio" [B,14], "t" [B]},
NaN resets counted in `metrics["nan_resets"]` [B].

One tick is one call of a persistent `mujoco.rollout.Rollout` (a thread pool over
all cores) with nstep = substeps and the action held; each world has its own
MjModel copy whose slot geoms / bodies carry that env's object classes (the
same fields `scene.slot_model` replaces in MJX, rewritten only when a class
changes). Absent slots are pinned at their park pose after each tick, as in MJX.

`run_expert_cpu` drives the JAX scripted expert on this env: per tick the C
state goes to one jitted, vmapped `expert_step`, whose actions come back to C.
The expert reads body / site frames; `kinematics="host"` computes them with
MuJoCo C (`mj_kinematics` per world), `kinematics="jax"` with `mjx.kinematics`
inside the jitted call. Either way the frames are those of the qpos at the
start of the tick's last physics step, which is what `mjx.step` leaves in
`mjx.Data`, so the expert sees what it sees in the MJX env.
"""
from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import functools
import os
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from arms_jax.plumbing.errors import ConfigError, SimError
from sim_mjx import expert as ex
from sim_mjx import objects
from sim_mjx.config import SimConfig
from sim_mjx.env import State
from sim_mjx.scene import Scene, _class_table_np, build_scene, slot_model

KINEMATICS = ("host", "jax")
# run_expert_cpu's default: split the batch in two from this many envs (on 2 cores the split was
# even at 128 envs and 13 % faster at 256, and slower below; docs/BENCHMARKS.md)
PIPELINE_MIN_BATCH = 128
_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CData:
    """Batched MuJoCo C physics (host float64). state [B, nstate]: mjSTATE_FULLPHYSICS vectors after the
    tick; prev_qpos [B, nq]: qpos at the start of the tick's last physics step (the frames' pose)."""
    state: np.ndarray
    prev_qpos: np.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KinData:
    """The mjx.Data fields the expert reads, one env (batch them on a leading axis):
    qpos [nq], xpos [nbody,3], xmat [nbody,3,3], site_xpos [nsite,3]."""
    qpos: Any
    xpos: Any
    xmat: Any
    site_xpos: Any


class CpuDualArmEnv:
    """`cfg.num_envs` MuJoCo C worlds of the dual-arm scene, stepped together.

    nthread: rollout threads (default: all cores). `scene` may be shared with a DualArmEnv.
    """

    def __init__(self, cfg: SimConfig, scene: Optional[Scene] = None, nthread: Optional[int] = None):
        self.cfg = cfg
        self.scene = scene if scene is not None else build_scene(cfg)
        sc, m = self.scene, self.scene.model
        self.num_envs = int(cfg.num_envs)
        self.nthread = int(nthread or os.cpu_count() or 1)
        if self.nthread < 1:
            raise ConfigError(f"cpu_env nthread: expected an int >= 1, got {nthread}")
        self.models = [copy.deepcopy(m) for _ in range(self.num_envs)]
        self._datas = [mujoco.MjData(m) for _ in range(self.nthread)]
        self._pool = rollout.Rollout(nthread=self.nthread)
        self._kin_data = mujoco.MjData(m)
        self.nstate = mujoco.mj_stateSize(m, _SPEC)
        # offsets of qpos / qvel / time inside a FULLPHYSICS vector (time, qpos, qvel, act, ...)
        self._q0, self._v0 = 1, 1 + m.nq
        self._home_state = self._state_of(sc.home_qpos())
        self._loaded = np.full((self.num_envs, sc.num_slots), -1, np.int32)  # classes written into models
        self._slot_kind = np.array([objects.KINDS.index(k) for k in sc.slot_kind], np.int32)
        self._class_kind = np.asarray(objects.class_table()["kind"])
        self._default_class = np.array([sc.slot_classes(s)[0] if len(sc.slot_classes(s))
                                        else objects.class_ids_of_kind(sc.slot_kind[s])[0]
                                        for s in range(sc.num_slots)], np.int32)
        self._park7 = np.concatenate([sc.park_pos, np.tile([1.0, 0, 0, 0], (sc.num_slots, 1))], 1)
        self._bufs: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def close(self) -> None:
        """Stop the rollout thread pool."""
        self._pool.close()

    def _state_of(self, qpos: np.ndarray) -> np.ndarray:
        m = self.scene.model
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        d.ctrl[:] = self.scene.home_qpos14
        mujoco.mj_forward(m, d)
        x = np.zeros(self.nstate)
        mujoco.mj_getState(m, d, x, _SPEC)
        return x

    # ---- per-env object classes in the C models --------------------------------------------------
    def _load_classes(self, slot_class: np.ndarray, idx: range) -> None:
        """Write the slot classes [len(idx), S] of envs `idx` into their MjModels (only what changed)."""
        sc, tab = self.scene, _class_table_np(self.scene.cfg.cup_sides)
        for i, s in zip(*np.nonzero(slot_class != self._loaded[idx.start:idx.stop])):
            b = idx[i]
            m, c = self.models[b], int(slot_class[i, s])
            g, body = sc.slot_geom[s], sc.slot_body[s]
            if sc.slot_kind[s] != "hull":  # hull slots keep the compiled cup mesh, as in slot_model
                m.geom_size[g] = tab["size"][c]
                m.geom_rbound[g] = tab["rbound"][c]
                m.geom_aabb[g, 3:] = _aabb_half(sc.slot_kind[s], tab["size"][c])
            m.geom_rgba[g] = tab["rgba"][c]
            m.body_mass[body] = tab["mass"][c]
            m.body_inertia[body] = tab["inertia"][c]
            self._loaded[b, s] = c

    def model_for(self, b: int) -> mujoco.MjModel:
        """The MuJoCo C model of env `b` (its slot classes as of the last step / place)."""
        return self.models[b]

    # ---- brax-style API (batched) ----------------------------------------------------------------
    def reset(self, rng) -> State:
        """Home pose, every slot parked and empty, t = 0. rng: one key (split into B) or a batch of B keys."""
        B, S = self.num_envs, self.scene.num_slots
        keys = np.asarray(jax.random.key_data(rng) if jnp.issubdtype(getattr(rng, "dtype", None),
                                                                      jax.dtypes.prng_key) else rng)
        if keys.ndim == 1:
            keys = np.asarray(jax.random.split(jnp.asarray(keys), B))
        if keys.shape[0] != B:
            raise ConfigError(f"cpu_env.reset rng: expected one key or {B} keys (sim.num_envs), "
                              f"got shape {keys.shape}")
        state = np.tile(self._home_state, (B, 1))
        info = {"t": np.zeros(B, np.int32), "rng": keys,
                "slot_class": np.tile(self._default_class, (B, 1)), "slot_present": np.zeros((B, S), bool),
                "slot_uid": np.full((B, S), -1, np.int32), "nan_reset": np.zeros(B, bool)}
        data = CData(state=state, prev_qpos=state[:, self._q0:self._v0].copy())
        return State(pipeline_state=data, obs=self._observe(data, info), reward=np.zeros(B), done=np.zeros(B),
                     metrics={"nan_resets": np.zeros(B, np.int32)}, info=info)

    def step(self, state: State, action, rows: Optional[slice] = None) -> State:
        """One control tick. action: [B,14] joint-position targets (ALOHA order), clipped to the ctrl range.

        rows: which envs `state` holds (default all B; `take(state, rows)` makes such a part), so two
        halves of the batch can be stepped apart (see `run_expert_cpu`).
        """
        sc, m = self.scene, self.scene.model
        rows = rows or slice(0, self.num_envs)
        idx = range(self.num_envs)[rows]
        if idx.step != 1:
            raise SimError(f"cpu_env.step rows: expected a contiguous slice of env indices, got {rows}")
        n, nb = sc.substeps, len(idx)
        action = np.asarray(action, np.float64)
        if action.shape != (nb, m.nu):
            raise SimError(f"cpu_env.step action: expected shape {(nb, m.nu)}, got {action.shape}")
        info = state.info
        self._load_classes(info["slot_class"], idx)
        out, ctrl = self._buffers(nb)
        ctrl[:] = np.clip(action, sc.ctrl_low, sc.ctrl_high)[:, None, :]
        x0 = np.ascontiguousarray(state.pipeline_state.state)
        self._pool.rollout(self.models[rows], self._datas, x0, ctrl, control_spec=mujoco.mjtState.mjSTATE_CTRL,
                           skip_checks=True, nstep=n, state=out)
        x = out[:, -1].copy()
        prev_q = (out[:, -2] if n > 1 else x0)[:, self._q0:self._v0].copy()
        self._pin_parked(x, info["slot_present"])
        # MuJoCo C resets a diverging world to qpos0 itself (its clock restarts), so a clock that did
        # not advance by the tick counts like a NaN
        finite = np.isfinite(x).all(1) & (x[:, 0] >= x0[:, 0] + 0.5 * n * m.opt.timestep)
        bad = ~finite
        info = {**info, "t": info["t"] + 1, "nan_reset": bad}
        metrics = state.metrics
        if bad.any():  # rare: the resets' bookkeeping only then (a tick's fixed cost counts at small B)
            x[bad] = self._home_state
            prev_q[bad] = self._home_state[self._q0:self._v0]
            info.update(slot_present=info["slot_present"] & finite[:, None],
                        slot_uid=np.where(bad[:, None], -1, info["slot_uid"]))
            metrics = {**metrics, "nan_resets": metrics["nan_resets"] + bad.astype(np.int32)}
        data = CData(state=x, prev_qpos=prev_q)
        return state.replace(pipeline_state=data, obs=self._observe(data, info), info=info, metrics=metrics,
                             reward=np.zeros(nb), done=np.zeros(nb))

    def _buffers(self, nb: int) -> tuple[np.ndarray, np.ndarray]:
        """Reused rollout output [nb, substeps, nstate] and control [nb, substeps, nu] arrays."""
        if nb not in self._bufs:
            n, m = self.scene.substeps, self.scene.model
            self._bufs[nb] = (np.zeros((nb, n, self.nstate)), np.zeros((nb, n, m.nu)))
        return self._bufs[nb]

    def _pin_parked(self, x: np.ndarray, present: np.ndarray) -> None:
        """Absent slots [B,S] of states x [B,nstate] back to their park pose, at rest (in place)."""
        sc = self.scene
        for s in np.flatnonzero(~present.all(0)):  # only slots absent somewhere
            qa, va = self._q0 + sc.slot_qpos_adr[s], self._v0 + sc.slot_dof_adr[s]
            away = ~present[:, s]
            x[away, qa:qa + 7] = self._park7[s]
            x[away, va:va + 6] = 0.0

    def qpos(self, state: State) -> np.ndarray:
        """[B, nq] joint positions after the tick."""
        return state.pipeline_state.state[:, self._q0:self._v0]

    def qvel(self, state: State) -> np.ndarray:
        """[B, nv] joint velocities after the tick."""
        m = self.scene.model
        return state.pipeline_state.state[:, self._v0:self._v0 + m.nv]

    def proprio(self, qpos: np.ndarray) -> np.ndarray:
        """f32[B,14] ALOHA-order joint positions, grippers normalised to 0 (closed) .. 1 (open)."""
        sc = self.scene
        grip = np.clip(qpos[:, sc.gripper_qpos_adr[:, 0]] / sc.finger_travel, 0.0, 1.0)
        return np.concatenate([qpos[:, sc.arm_qpos_adr[0]], grip[:, :1], qpos[:, sc.arm_qpos_adr[1]], grip[:, 1:]],
                              1).astype(np.float32)

    def _observe(self, data: CData, info: dict) -> dict:
        return {"proprio": self.proprio(data.state[:, self._q0:self._v0]), "t": info["t"]}

    # ---- objects ---------------------------------------------------------------------------------
    def place_object(self, state: State, slot: int, class_id, pos, quat=(1.0, 0.0, 0.0, 0.0), uid=-1) -> State:
        """"A person places an item" in every env: slot `slot` becomes class `class_id` ([B] or one int)
        at pos ([B,3] or [3]), quat ([B,4] or [4], w x y z). A class of another kind than the slot's
        raises SimError."""
        B = self.num_envs
        cls = np.broadcast_to(np.asarray(class_id, np.int32), (B,))
        bad = self._class_kind[cls] != self._slot_kind[slot]
        if bad.any():
            c = objects.CLASSES[int(cls[bad][0])]
            raise SimError(f"place_object: expected a class of kind {self.scene.slot_kind[slot]!r} for slot "
                           f"{slot}, got {c.name!r} ({c.kind})")
        q7 = np.concatenate([np.broadcast_to(np.asarray(pos, np.float64), (B, 3)),
                             np.broadcast_to(np.asarray(quat, np.float64), (B, 4))], 1)
        return self._set_slot(state, slot, q7, cls, True, uid)

    def remove_object(self, state: State, slot: int) -> State:
        """The item in `slot` leaves every env: parked out of view, slot marked empty."""
        return self._set_slot(state, slot, np.tile(self._park7[slot], (self.num_envs, 1)),
                              state.info["slot_class"][:, slot], False, -1)

    def _set_slot(self, state: State, slot: int, q7, cls, present: bool, uid) -> State:
        sc = self.scene
        x, prev_q = state.pipeline_state.state.copy(), state.pipeline_state.prev_qpos.copy()
        qa, va = sc.slot_qpos_adr[slot], sc.slot_dof_adr[slot]
        x[:, self._q0 + qa:self._q0 + qa + 7] = q7
        x[:, self._v0 + va:self._v0 + va + 6] = 0.0
        prev_q[:, qa:qa + 7] = q7
        info = dict(state.info)
        for k, v in (("slot_class", cls), ("slot_present", present), ("slot_uid", uid)):
            info[k] = info[k].copy()
            info[k][:, slot] = v
        return state.replace(pipeline_state=CData(state=x, prev_qpos=prev_q), info=info)


def _aabb_half(kind: str, size: np.ndarray) -> np.ndarray:
    """Local bounding-box half extents MuJoCo C's broadphase uses for a primitive geom."""
    r, h, z = size
    return {"sphere": np.array([r, r, r]), "capsule": np.array([r, r, r + h]),
            "box": np.array([r, h, z])}[kind]


# ---- the expert on the C path --------------------------------------------------------------------

def host_kinematics(env: CpuDualArmEnv, state: State) -> KinData:
    """KinData [B,...] from MuJoCo C `mj_kinematics` of each world's frame pose (prev_qpos)."""
    m, d = env.scene.model, env._kin_data
    q = state.pipeline_state.prev_qpos
    B = q.shape[0]
    xpos, xmat, site = np.empty((B, m.nbody, 3)), np.empty((B, m.nbody, 9)), np.empty((B, m.nsite, 3))
    for b in range(B):
        d.qpos[:] = q[b]
        mujoco.mj_kinematics(m, d)
        xpos[b], xmat[b], site[b] = d.xpos, d.xmat, d.site_xpos
    f = lambda a: a.astype(np.float32)  # noqa: E731
    return KinData(qpos=f(q), xpos=f(xpos), xmat=f(xmat), site_xpos=f(site))


@functools.lru_cache(maxsize=8)
def _expert_fn(scene: Scene, kinematics: str, cfg: ex.ExpertConfig):
    """jit(vmap(expert tick)): (frames, slot_class [B,S], expert state [B], commands [B,2]) ->
    (action [B,14], expert state, primitive [B,2], event valid [B,2])."""
    mjx_model = scene.mjx_model("jax")
    ex._constants(scene)  # its cache holds arrays: fill it outside any trace so none leaks a tracer
    template = mjx.make_data(scene.mjx_layout_model(), impl="jax")

    def one(frames, slot_class, es, cmds):
        mm = slot_model(scene, mjx_model, slot_class)
        if kinematics == "jax":
            data = mjx.kinematics(mjx_model, template.replace(qpos=frames))
        else:
            data = frames
        action, es, info = ex.expert_step(scene, mm, data, es, cmds, cfg)
        return action, es, info["primitive"], info["event"]["valid"]
    return jax.jit(jax.vmap(one))


def expert_tick(env: CpuDualArmEnv, state: State, expert_state: ex.ExpertState, commands: ex.Command,
                kinematics: str = "host", cfg: ex.ExpertConfig = ex.ExpertConfig()):
    """One expert decision for the whole batch from the C state. commands: Command with leading [B,2].
    Returns (action np.float32 [B,14], expert state [B], primitive [B,2], event valid [B,2])."""
    if kinematics not in KINEMATICS:
        raise ConfigError(f"run_expert_cpu kinematics: expected one of {', '.join(KINEMATICS)}, got {kinematics!r}")
    frames = (host_kinematics(env, state) if kinematics == "host"
              else state.pipeline_state.prev_qpos.astype(np.float32))
    fn = _expert_fn(env.scene, kinematics, cfg)
    action, es, prim, ev = fn(frames, state.info["slot_class"], expert_state, commands)
    return np.asarray(action), es, prim, ev


@functools.lru_cache(maxsize=8)
def _init_expert_state(scene: Scene, batch: int) -> ex.ExpertState:
    """expert_init for `batch` envs (jitted and cached: an un-jitted vmap dispatches op by op, ms a call)."""
    return jax.jit(jax.vmap(lambda _: ex.expert_init(scene)))(jnp.arange(batch))


def broadcast_commands(commands: ex.Command, batch: int) -> ex.Command:
    """Commands [2] (same for every env) or [B,2] -> [B,2]."""
    lead = np.ndim(commands.active)
    if lead == 1:
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), commands)
    if lead != 2 or np.shape(commands.active)[0] != batch:
        raise ConfigError(f"run_expert_cpu commands: expected leading axes [2] or [{batch},2], "
                          f"got {np.shape(commands.active)}")
    return commands


def take(tree, rows: slice):
    """The envs `rows` of a batched pytree (State, ExpertState, Command, ...)."""
    return jax.tree_util.tree_map(lambda a: a[rows], tree)


def concat(trees, axis: int = 0):
    """Batched pytrees joined along the env axis (NumPy leaves stay NumPy, JAX leaves JAX)."""
    def cat(*xs):
        return np.concatenate(xs, axis) if isinstance(xs[0], np.ndarray) else jnp.concatenate(xs, axis)
    return jax.tree_util.tree_map(cat, *trees)


def run_expert_cpu(env: CpuDualArmEnv, state: State, commands: ex.Command, ticks: int,
                   expert_state: Optional[ex.ExpertState] = None, kinematics: str = "host",
                   cfg: ex.ExpertConfig = ex.ExpertConfig(), pipeline: Optional[bool] = None):
    """Batched expert rollout on the C path: `ticks` ticks of expert_step -> CpuDualArmEnv.step.

    commands: Command [2] or [B,2] (held every tick). expert_state: [B] (default expert_init for all).
    pipeline: split the batch in two halves and step one half in MuJoCo C (a worker thread; rollout
    releases the GIL) while the expert decides for the other, so the C pool and XLA overlap; every
    env still gets exactly the tick sequence expert -> step. None: pipeline from PIPELINE_MIN_BATCH
    envs up (below it the halves' extra calls cost more than the overlap saves). Returns (state, expert_state, trace) with
    trace {"action" f32[T,B,14], "primitive" i32[T,B,2], "event" bool[T,B,2], "qpos" f64[T,B,nq]}.
    """
    B = env.num_envs
    commands = broadcast_commands(commands, B)
    if expert_state is None:
        expert_state = _init_expert_state(env.scene, B)
    if pipeline is None:
        pipeline = B >= PIPELINE_MIN_BATCH
    groups = [slice(0, B // 2), slice(B // 2, B)] if pipeline and B >= 2 else [slice(0, B)]
    st = [take(state, g) for g in groups]
    es = [take(expert_state, g) for g in groups]
    cm = [take(commands, g) for g in groups]
    traces = [[] for _ in groups]

    def decide(k):
        action, es[k], prim, ev = expert_tick(env, st[k], es[k], cm[k], kinematics, cfg)
        return action, prim, ev

    def advance(k, action):
        return env.step(st[k], action, rows=groups[k])

    def record(k, action, prim, ev):
        traces[k].append((action, np.asarray(prim), np.asarray(ev), env.qpos(st[k]).copy()))

    if len(groups) == 1:
        for _ in range(ticks):
            action, prim, ev = decide(0)
            st[0] = advance(0, action)
            record(0, action, prim, ev)
    elif ticks > 0:
        with concurrent.futures.ThreadPoolExecutor(1) as worker:
            pending = decide(0)
            fut = worker.submit(advance, 0, pending[0])
            for t in range(ticks):
                other = decide(1)                     # overlaps half 0's physics
                st[0] = fut.result()
                record(0, *pending)
                fut = worker.submit(advance, 1, other[0])
                if t + 1 < ticks:
                    pending = decide(0)               # overlaps half 1's physics
                st[1] = fut.result()
                record(1, *other)
                if t + 1 < ticks:
                    fut = worker.submit(advance, 0, pending[0])
    nq = env.scene.model.nq
    empty = (np.zeros((0, 0, 14), np.float32), np.zeros((0, 0, 2), np.int32), np.zeros((0, 0, 2), bool),
             np.zeros((0, 0, nq)))
    per_group = [tuple(np.stack(x) for x in zip(*tr)) if tr else empty for tr in traces]
    cols = [np.concatenate(c, axis=1) for c in zip(*per_group)]
    trace = dict(zip(("action", "primitive", "event", "qpos"), cols))
    return concat(st) if len(st) > 1 else st[0], concat(es) if len(es) > 1 else es[0], trace
