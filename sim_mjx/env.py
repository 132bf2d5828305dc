"""The batched dual-arm env: brax-style `reset(rng) -> State`, `step(state, action) -> State`.

Single-env pure functions; batch them with `jax.vmap`, run time with `lax.scan`.
One control tick (ctrl_dt = 0.02 s, 50 Hz) applies the 14-d joint-position target
(ALOHA order, grippers normalised 0 closed .. 1 open) for `substeps` physics steps.

Objects live in `scene.num_slots` free-body slots. `place_object` teleports a
slot onto the table with a class, `remove_object` parks it again; the slot's
class reaches physics through `scene.slot_model` every step. A NaN/Inf in the
physics state resets that env's physics to home (all slots parked) and counts
it in `metrics["nan_resets"]`; other envs in the batch are untouched. A tick whose
contacts fill the MJX contact budget (`sim.max_contact_points` active contacts:
some may have been dropped) sets `info["contact_full"]` and counts in
`metrics["contact_full"]`.
"""
from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from arms_jax.plumbing.errors import SimError
from sim_mjx import objects, precision
from sim_mjx.config import SimConfig
from sim_mjx.scene import Scene, build_scene, slot_model


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Env state (field names follow brax.envs.base.State).

    pipeline_state: mjx.Data. obs: {"proprio" f32[14], "t" i32[] (+ "rgb" u8[H,W,3], "depth" f16[H,W]
    with the camera)}. reward, done: f32[]. metrics: {"nan_resets" i32[], "contact_full" i32[]}.
    info: {"t" i32[], "rng" key, "slot_class" i32[S], "slot_present" bool[S], "slot_uid" i32[S],
    "nan_reset" bool[] (this tick), "contact_full" bool[] (this tick), "obj_id" i32[H,W] with the camera}.
    """
    pipeline_state: Any
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict

    def replace(self, **kw) -> "State":
        return dataclasses.replace(self, **kw)


def _concrete_false(x) -> bool:
    """True when `x` is a concrete boolean False (False for tracers)."""
    try:
        return not bool(x)
    except jax.errors.ConcretizationTypeError:
        return False


def _tree_where(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _reset_where(pred, home: mjx.Data, data: mjx.Data, impl: str) -> mjx.Data:
    """`home` where `pred` (a NaN reset), else `data`.

    For MJX-Warp only the public fields are selected and `_impl` stays `data`'s: its contact
    buffers are outputs of Warp's collision call, recomputed by the next step, and a per-env select
    of them under `vmap` leaks tracers out of MJX-Warp's batching rule (UnexpectedTracerError).
    """
    if impl != "warp":
        return _tree_where(pred, home, data)
    names = [f.name for f in dataclasses.fields(data) if f.name != "_impl"]
    return data.replace(**{n: _tree_where(pred, getattr(home, n), getattr(data, n)) for n in names})


class DualArmEnv:
    """Two arms, a table, three receptacles, `cfg.num_slots` object slots.

    `scene` may be passed to share one compiled scene between envs.
    """

    def __init__(self, cfg: SimConfig, scene: Optional[Scene] = None):
        self.cfg = cfg
        self.scene = scene if scene is not None else build_scene(cfg)
        self.mjx_model = self.scene.mjx_model(cfg.impl)
        self._camera = None
        if cfg.camera:
            if importlib.util.find_spec("sim_mjx.camera") is None:
                raise SimError("sim.camera: expected the sim_mjx.camera module for rgb/depth, found none")
            from sim_mjx import camera
            self._camera = camera
        sc = self.scene
        self._arm_q = jnp.asarray(sc.arm_qpos_adr)
        self._grip_q = jnp.asarray(sc.gripper_qpos_adr[:, 0])
        self._low, self._high = jnp.asarray(sc.ctrl_low, jnp.float32), jnp.asarray(sc.ctrl_high, jnp.float32)
        self._slot_q = jnp.asarray(sc.slot_qpos_adr)
        self._slot_v = jnp.asarray(sc.slot_dof_adr)
        self._park = jnp.asarray(np.concatenate([sc.park_pos, np.tile([1.0, 0, 0, 0], (sc.num_slots, 1))], 1),
                                 jnp.float32)
        self._slot_kind = jnp.asarray([objects.KINDS.index(k) for k in sc.slot_kind], jnp.int32)
        self._class_kind = jnp.asarray(objects.class_table()["kind"])
        self._default_class = jnp.asarray([sc.slot_classes(s)[0] if len(sc.slot_classes(s))
                                           else objects.class_ids_of_kind(sc.slot_kind[s])[0]
                                           for s in range(sc.num_slots)], jnp.int32)
        self._home = self._home_data()

    # ---- physics state -------------------------------------------------------------------------
    def _home_data(self) -> mjx.Data:
        """Home pose after MuJoCo C forward, so positions, frames and cameras are valid from tick 0."""
        m = self.scene.mjx_layout_model()
        d = mujoco.MjData(m)
        d.qpos[:] = self.scene.home_qpos()
        d.ctrl[:] = self.scene.home_qpos14
        mujoco.mj_forward(m, d)
        dx = mjx.put_data(m, d, impl=self.cfg.impl)
        ref = mjx.make_data(m, impl=self.cfg.impl)  # the exact pytree (shapes, dtypes) mjx.step returns
        return jax.tree_util.tree_map(lambda a, b: jnp.asarray(a, b.dtype).reshape(b.shape), dx, ref)

    def model_for(self, info: dict) -> mjx.Model:
        """The MJX model of one env with its slot classes (`info["slot_class"]` [S])."""
        return slot_model(self.scene, self.mjx_model, info["slot_class"])

    def _pin_parked(self, data: mjx.Data, present: jax.Array) -> mjx.Data:
        """Hold absent slots at their park pose with zero velocity (they never drift or fall)."""
        qpos, qvel = data.qpos, data.qvel
        for s in range(self.scene.num_slots):
            qa, va = int(self.scene.slot_qpos_adr[s]), int(self.scene.slot_dof_adr[s])
            qpos = qpos.at[qa:qa + 7].set(jnp.where(present[s], qpos[qa:qa + 7], self._park[s]))
            qvel = qvel.at[va:va + 6].set(jnp.where(present[s], qvel[va:va + 6], 0.0))
        return data.replace(qpos=qpos, qvel=qvel)

    def _contact_full(self, data: mjx.Data) -> jax.Array:
        """bool[]: every one of the `max_contact_points` contacts MJX kept is active (dist < 0),
        so deeper-ranked ones may have been dropped this tick (never with no budget or impl warp)."""
        k = self.cfg.max_contact_points
        if self.cfg.impl != "jax" or k <= 0 or data._impl.contact.dist.shape[-1] < k:
            return jnp.zeros((), bool)
        return jnp.sum(data._impl.contact.dist < 0) >= k

    def proprio(self, data: mjx.Data) -> jax.Array:
        """f32[14] ALOHA-order joint positions, grippers normalised to 0 (closed) .. 1 (open)."""
        q = data.qpos
        grip = jnp.clip(q[self._grip_q] / self.scene.finger_travel, 0.0, 1.0)
        return jnp.concatenate([q[self._arm_q[0]], grip[:1], q[self._arm_q[1]], grip[1:]]).astype(jnp.float32)

    def _observe(self, data: mjx.Data, info: dict) -> tuple[dict, dict]:
        obs = {"proprio": self.proprio(data), "t": info["t"]}
        if self._camera is not None:
            rgb, depth, obj_id = self._camera.render(self.scene, self.model_for(info), data, self.cfg)
            obs["rgb"], obs["depth"] = rgb, depth
            info = {**info, "obj_id": obj_id}
        return obs, info

    # ---- brax-style API --------------------------------------------------------------------------
    @precision.physics
    def reset(self, rng: jax.Array) -> State:
        """Home pose, every slot parked and empty, t = 0."""
        S = self.scene.num_slots
        info = {"t": jnp.zeros((), jnp.int32), "rng": rng,
                "slot_class": self._default_class, "slot_present": jnp.zeros((S,), bool),
                "slot_uid": jnp.full((S,), -1, jnp.int32), "nan_reset": jnp.zeros((), bool),
                "contact_full": jnp.zeros((), bool)}
        data = self._home
        obs, info = self._observe(data, info)
        return State(pipeline_state=data, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()),
                     metrics={"nan_resets": jnp.zeros((), jnp.int32), "contact_full": jnp.zeros((), jnp.int32)},
                     info=info)

    @precision.physics
    def step(self, state: State, action: jax.Array) -> State:
        """One control tick. action: f32[14] joint-position targets (ALOHA order), clipped to the ctrl range."""
        info = state.info
        model = self.model_for(info)
        ctrl = jnp.clip(action.astype(jnp.float32), self._low, self._high)
        data = state.pipeline_state.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, self.scene.substeps, lambda _, d: mjx.step(model, d), data)
        data = self._pin_parked(data, info["slot_present"])
        full = self._contact_full(data)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        bad = ~finite
        data = _reset_where(bad, self._home, data, self.cfg.impl)
        info = {**info, "t": info["t"] + 1, "nan_reset": bad, "contact_full": full,
                "slot_present": info["slot_present"] & finite,
                "slot_uid": jnp.where(bad, -1, info["slot_uid"])}
        obs, info = self._observe(data, info)
        metrics = {**state.metrics, "nan_resets": state.metrics["nan_resets"] + bad.astype(jnp.int32),
                   "contact_full": state.metrics["contact_full"] + full.astype(jnp.int32)}
        return state.replace(pipeline_state=data, obs=obs, info=info, metrics=metrics,
                             reward=jnp.zeros(()), done=jnp.zeros(()))

    # ---- objects ---------------------------------------------------------------------------------
    def place_object(self, state: State, slot, class_id, pos, quat=(1.0, 0.0, 0.0, 0.0), uid=-1) -> State:
        """"A person places an item": slot `slot` becomes class `class_id` at pos [3], quat [4] (w,x,y,z).

        slot, class_id may be traced ints. The class must have the slot's geom kind
        (`scene.slot_classes(slot)`): a mismatch raises SimError when both are concrete
        and is a no-op when traced (the slot stays as it was).
        """
        ok = self._class_kind[class_id] == self._slot_kind[slot]
        if _concrete_false(ok):
            raise SimError(f"place_object: expected a class of kind {self.scene.slot_kind[int(slot)]!r} for "
                           f"slot {int(slot)}, got {objects.CLASSES[int(class_id)].name!r} "
                           f"({objects.CLASSES[int(class_id)].kind})")
        q7 = jnp.concatenate([jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32)])
        return self._set_slot(state, slot, q7, ok, class_id, True, uid)

    def remove_object(self, state: State, slot) -> State:
        """The item in `slot` leaves: park it out of view, mark the slot empty."""
        return self._set_slot(state, slot, self._park[slot], True, state.info["slot_class"][slot], False, -1)

    def _set_slot(self, state, slot, q7, ok, class_id, present, uid) -> State:
        d, info = state.pipeline_state, state.info
        qa, va = self._slot_q[slot], self._slot_v[slot]
        qpos = jax.lax.dynamic_update_slice(d.qpos, jnp.where(ok, q7, jax.lax.dynamic_slice(d.qpos, (qa,), (7,))),
                                            (qa,))
        qvel = jax.lax.dynamic_update_slice(d.qvel, jnp.where(ok, 0.0, jax.lax.dynamic_slice(d.qvel, (va,), (6,))),
                                            (va,))
        upd = lambda a, v: a.at[slot].set(jnp.where(ok, v, a[slot]))  # noqa: E731
        info = {**info, "slot_class": upd(info["slot_class"], class_id),
                "slot_present": upd(info["slot_present"], present),
                "slot_uid": upd(info["slot_uid"], uid)}
        return state.replace(pipeline_state=d.replace(qpos=qpos, qvel=qvel), info=info)

    def object_pose(self, state: State, slot) -> tuple[jax.Array, jax.Array]:
        """(pos [3], quat [4]) of slot `slot` from qpos."""
        q7 = jax.lax.dynamic_slice(state.pipeline_state.qpos, (self._slot_q[slot],), (7,))
        return q7[:3], q7[3:]


def place_object(env: DualArmEnv, state: State, slot, class_id, pos, quat=(1.0, 0.0, 0.0, 0.0), uid=-1) -> State:
    """Module-level form of `DualArmEnv.place_object`."""
    return env.place_object(state, slot, class_id, pos, quat, uid)


def remove_object(env: DualArmEnv, state: State, slot) -> State:
    """Module-level form of `DualArmEnv.remove_object`."""
    return env.remove_object(state, slot)
