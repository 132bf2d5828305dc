"""SimConfig (the `sim` section) and StreamConfig (the `stream` section), with presets.

Owned by `sim_mjx`; extend fields here, keep `PRESETS` complete.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from arms_jax.plumbing.errors import ConfigError, did_you_mean
from arms_jax.plumbing.sections import one_of, ranged


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The batched dual-arm world: envs, physics backend, control rate, objects, camera.

    `num_slots` object free bodies are allocated (slot i hosts classes of kind
    `objects.KINDS[i % 4]`); docs/BENCHMARKS.md "World: object slots" gives the
    measurement behind the default. `mjcf_override` names an MJCF file used
    instead of the generated scene (it must keep the generated names).
    `object_classes` restricts which classes streams may place (empty: all).
    """
    num_envs: int = ranged(8, lo=1)
    impl: str = one_of("jax", ("jax", "warp"))
    ctrl_dt: float = ranged(0.02, lo=0.0, lo_open=True)
    physics_dt: float = ranged(0.005, lo=0.0, hi=0.02, lo_open=True)
    # The constraint solver (MJCF option/solver, both backends): MJX implements Newton and CG. CG at
    # 4 iterations loses every grasp (docs/BENCHMARKS.md "The constraint solver and a tighter budget").
    solver: str = one_of("Newton", ("Newton", "CG"))
    solver_iterations: int = ranged(4, lo=1, hi=100)
    ls_iterations: int = ranged(6, lo=1, hi=100)
    num_slots: int = ranged(4, lo=1, hi=16)
    # MJX (impl jax) contact budget, written into the MJCF as the custom numerics MJX reads:
    # keep the max_contact_points deepest contacts (the constraint rows the solver carries)
    # and, per collision function, the max_geom_pairs pairs nearest by bounding sphere.
    # 0 = no limit (every candidate pair, every contact slot: 625 slots at 8 slots).
    # MuJoCo C (the CPU path, mujoco.rollout) ignores both. Chosen from measured oracle
    # rollouts (at most 27 touching contacts, a touching pair's rank at most 7) and the Oracle's
    # success under 32/8 and 64/16 on the same episodes: docs/BENCHMARKS.md "World: contact budget".
    max_contact_points: int = ranged(32, lo=0)
    max_geom_pairs: int = ranged(8, lo=0)
    # The MJX model's mass-matrix / constraint-Jacobian layout (MuJoCo C keeps the MJCF's). MJX's
    # "auto" is sparse from nv >= 60, which the 8-slot world (nv 64) crosses; dense measured no
    # faster on an H100 (docs/BENCHMARKS.md "World: MJX Jacobian and the expert's share").
    mjx_jacobian: str = one_of("auto", ("auto", "dense", "sparse"))
    object_classes: tuple[str, ...] = ()
    # Sides of the cup hull (a frustum of a regular polygon, 2 x sides vertices): the hull's narrow
    # phase is most of MJX's physics step on a CPU (docs/BENCHMARKS.md "Inside the physics step").
    cup_sides: int = ranged(12, lo=3, hi=16)
    camera: bool = False
    wrist_cameras: bool = False
    camera_width: int = ranged(64, lo=8, hi=1024)
    camera_height: int = ranged(64, lo=8, hi=1024)
    camera_fovy: float = ranged(70.0, lo=10.0, hi=150.0)
    mjcf_override: Optional[str] = None
    # Arm-arm contact queries (sim_mjx/contacts.py): the collision label is
    # "signed distance < contact_margin" (m), looking contact_horizon ticks ahead.
    contact_margin: float = ranged(0.02, lo=0.0, hi=0.5)
    contact_horizon: int = ranged(16, lo=1, hi=200)

    @property
    def substeps(self) -> int:
        """Physics steps per control tick."""
        return int(round(self.ctrl_dt / self.physics_dt))

    def validate(self) -> None:
        n = self.ctrl_dt / self.physics_dt
        if abs(n - round(n)) > 1e-6:
            raise ConfigError(f"sim.physics_dt: expected a divisor of sim.ctrl_dt={self.ctrl_dt}, "
                              f"got {self.physics_dt}")
        from sim_mjx.objects import CLASS_NAMES  # local: objects imports trimesh
        for name in self.object_classes:
            if name not in CLASS_NAMES:
                raise ConfigError(f"sim.object_classes: expected names from {', '.join(CLASS_NAMES)}, "
                                  f"got {name!r}" + did_you_mean(name, CLASS_NAMES))


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """The staged stream episodes (sim_mjx.streams): length, event spacing, instruction templates.

    ticks: ticks per episode (50 Hz); skill_ticks: the ticks one pick-and-place
    takes, by which the composer spaces its events (the stream families need
    ticks >= 5 * skill_ticks); instructions: a template file replacing
    sim_mjx/data/instructions.json (same keys); family_weights: how many of
    every sum(family_weights) consecutive stream numbers are of family A, B,
    C, D (`train.build.stream_family`; (1, 1, 1, 1) = the families in turn, e.g.
    (1, 2, 1, 2) stages twice as many recall and overload streams).
    """
    ticks: int = ranged(1300, lo=1)
    skill_ticks: int = ranged(260, lo=1)
    instructions: Optional[str] = None
    family_weights: tuple[int, ...] = (1, 1, 1, 1)

    def validate(self) -> None:
        w = self.family_weights
        if len(w) != 4 or any(not 0 <= x <= 16 for x in w) or sum(w) < 1:
            raise ConfigError(f"stream.family_weights: expected 4 integers in 0..16 (families A, B, C, D), "
                              f"not all 0; got {tuple(w)}")


PRESETS: dict[str, SimConfig] = {
    "tiny": SimConfig(num_envs=4),
    # The stream families need 8 object slots (two of each kind); `tiny` keeps 4 for fast unit tests.
    "small": SimConfig(num_envs=256, num_slots=8),
    "compact": SimConfig(num_envs=256, num_slots=8),
    "base": SimConfig(num_envs=1024, num_slots=8),
    "pi05": SimConfig(num_envs=1024, num_slots=8),
}

STREAM_PRESETS: dict[str, StreamConfig] = {
    "tiny": StreamConfig(),
    "small": StreamConfig(),
    "compact": StreamConfig(),
    "base": StreamConfig(),
    "pi05": StreamConfig(),
}
