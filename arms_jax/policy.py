"""The ARMS policy: gate and embodied-state head every tick, the backbone only on events, one queue per arm.

    policy = Policy(policy_cfg, model_cfg, num_slots, scene)      # static description
    params = policy.init_params(key)
    pstate = policy.init_state(key, home14)
    action, pstate, info = policy.step(params, pstate, obs)        # obs: observation.PolicyObs

`step` is pure and vmap-able (batched eval and the runtime use it unchanged);
`batch_step` is the same tick for a batch [B] with one batch-level `lax.cond`
around the backbone, so a batched rollout skips the backbone on ticks where no
env needs it (under `vmap`, a per-env `cond` turns into a select that runs both
branches; docs/BENCHMARKS.md "Policy two-rate" measures the difference).

One tick:
  1. perceive (every tick): vision tokens of the head camera; the trigger gate over
     every spoken guard; the embodied-state head (primitive per arm + collision);
     the robot's completions this tick are written to memory; the newest recall
     instruction queries memory (retrieval scores, retrieved object id, pinned answer).
  2. decide (the backbone, only when woken): a gate turns on (rising edge), an
     instruction is new, an arm's work ran out while instructions stand, the
     collision flag changes while an arm has work (so the backbone can serialize
     or resume), or every `backbone_stride` ticks (Fixed-rate baseline). Context =
     image tokens, object tokens (+ recall pointer), instructions, fired gates,
     embodied-state sentence, memory sentence; outputs per arm mode
     (continue / begin / withhold), target slot, destination, and the flow chunk.
  3. act: each arm runs its own queue. A "begin" latches (target, destination) on a
     free arm (begin on a busy arm reads as continue), so a fired guard goes to the
     free arm while the other keeps its work. executor "skill": the scripted skill
     (sim_mjx.expert) moves the arm; "flow": the arm plays its 7 columns of the chunk.
     "withhold" holds the arm's pose. hard_interrupt: an arm that begins while the
     other is busy stops the other until it finishes (serial execution).

`info` holds every module's readout each tick (gate, state head, memory retrieval,
last decision logits, wake reasons), so the Probe protocol can read them without
executing (`probe`). The ablations (memory_mode, embodied_state, hard_interrupt,
backbone_stride) are data, `Switches` in the state: `init_state` takes them from the
PolicyConfig unless given, so every setting runs one compiled program (a switched-off
module still runs and is masked). The rollout helpers live in arms_jax.policy_rollout.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from arms_jax import context, decision, memory as memory_lib, sentences
from arms_jax.observation import TAG_POS, PolicyObs
from arms_jax.plumbing.errors import ConfigError
from arms_jax.plumbing.sections import check_section
from arms_jax.policy_config import PolicyConfig
from models import arms_model, flow, heads
from models import tokenizer as tok
from models.config import ModelConfig
from sim_mjx import expert, facts, objects, oracle, streams

CONTINUE, BEGIN, WITHHOLD = (heads.ARM_MODES.index(m) for m in ("continue", "begin", "withhold"))
NUM_ARMS = heads.NUM_ARMS
NUM_INSTR = streams.MAX_INSTR
EXECUTORS = ("skill", "flow")


@dataclasses.dataclass(frozen=True)
class Switches:
    """The ablation switches of one env as data (batched: leading axis on every leaf).

    memory_mode i32[] (index into memory.MODES; the memory holds the same code as its `mode`),
    embodied_state bool[], hard_interrupt bool[], backbone_stride i32[] (0 = event-driven).
    """
    memory_mode: jax.Array
    embodied_state: jax.Array
    hard_interrupt: jax.Array
    backbone_stride: jax.Array

    @classmethod
    def of(cls, pc: PolicyConfig) -> "Switches":
        """The switches a PolicyConfig names (its fields of the same names)."""
        return cls(memory_mode=memory_lib.mode_code(pc.memory_mode), embodied_state=jnp.asarray(pc.embodied_state),
                   hard_interrupt=jnp.asarray(pc.hard_interrupt),
                   backbone_stride=jnp.asarray(pc.backbone_stride, jnp.int32))


jax.tree_util.register_dataclass(Switches, data_fields=[f.name for f in dataclasses.fields(Switches)],
                                 meta_fields=[])
SWITCHED = tuple(f.name for f in dataclasses.fields(Switches))   # the PolicyConfig fields that are data


def canonical_config(pc: PolicyConfig) -> PolicyConfig:
    """`pc` with the switched fields at their defaults: configs that differ only in switches map to one
    Policy (hence one compiled program); pass `Switches.of(pc)` to `init_state` for the setting."""
    default = PolicyConfig()
    return dataclasses.replace(pc, **{k: getattr(default, k) for k in SWITCHED})


@dataclasses.dataclass(frozen=True)
class PolicyState:
    """Everything the policy carries between ticks (one env; batched: leading axis on every leaf).

    memory: memory.Memory. switches: Switches (the ablations, data). gate_on bool[N] last gate outputs;
    collision bool[] last collision flag.
    Per arm [2]: arm_open (has a latched task), arm_slot / arm_uid / arm_dest (its target; -1 none),
    arm_mode (last decided mode), arm_hold (withheld), forced_hold (stopped by a hard interrupt),
    ran_out (its work ended last tick), idle_ticks (ticks without a task since the backbone last
    ran), cmd_id (skills issued). echo bool[]: a gate or instruction woke the backbone last tick.
    idle_asks i32[]: backbone calls in a row that only the idle re-ask caused.
    queue f32[2,H,7], queue_idx i32[2]
    (flow executor). expert: sim_mjx.expert.ExpertState (skill executor; None for flow).
    recall_slot i32[] instruction slot of the newest recall (-1), recall_served bool[], recall_uid i32[]
    object id memory retrieval points to (-1). last_action f32[14]. key. backbone_calls, ticks i32[].
    decision: last backbone readout {"mode" [2,3], "slot" [2,S+1], "dest" [2,3]} logits.
    """
    memory: memory_lib.Memory
    switches: Switches
    gate_on: jax.Array
    collision: jax.Array
    arm_open: jax.Array
    arm_slot: jax.Array
    arm_uid: jax.Array
    arm_dest: jax.Array
    arm_mode: jax.Array
    arm_hold: jax.Array
    forced_hold: jax.Array
    ran_out: jax.Array
    idle_ticks: jax.Array
    echo: jax.Array
    idle_asks: jax.Array
    cmd_id: jax.Array
    queue: jax.Array
    queue_idx: jax.Array
    expert: Any
    recall_slot: jax.Array
    recall_served: jax.Array
    recall_uid: jax.Array
    last_action: jax.Array
    key: jax.Array
    backbone_calls: jax.Array
    ticks: jax.Array
    decision: dict


jax.tree_util.register_dataclass(PolicyState, data_fields=[f.name for f in dataclasses.fields(PolicyState)],
                                 meta_fields=[])


def _tree_where(pred: jax.Array, a: Any, b: Any) -> Any:
    """Select `a` where pred else `b`, leaf by leaf; pred has the leaves' leading (batch) shape."""
    def sel(x, y):
        return jnp.where(pred.reshape(pred.shape + (1,) * (x.ndim - pred.ndim)), x, y)
    return jax.tree.map(sel, a, b)


def _arm_cols(x: jax.Array) -> jax.Array:
    """[..., 14] -> [..., 2, 7] (left, right)."""
    return x.reshape(x.shape[:-1] + (NUM_ARMS, 7))


@dataclasses.dataclass(frozen=True)
class Policy:
    """Static description of an ARMS policy (hashable: closed over by jit).

    num_slots: object slots S (the env's `scene.num_slots`). scene: the sim_mjx Scene, required
    by the skill executor (receptacle targets, the expert's arm geometry).
    """
    policy_cfg: PolicyConfig
    model_cfg: ModelConfig
    num_slots: int
    scene: Any = None

    def __post_init__(self):
        check_section(self.policy_cfg, "policy")
        check_section(self.model_cfg, "model")
        pc, mc = self.policy_cfg, self.model_cfg
        if pc.executor == "skill" and self.scene is None:
            raise ConfigError("policy.executor: 'skill' needs the sim scene (Policy(scene=env.scene)); "
                              "use 'flow' without one")
        if mc.action_dim != 14:
            raise ConfigError(f"model.action_dim: expected 14 (two ALOHA arms), got {mc.action_dim}")
        if mc.vocab_size < tok.VOCAB_SIZE:
            raise ConfigError(f"model.vocab_size: expected >= {tok.VOCAB_SIZE} (the byte tokenizer), "
                              f"got {mc.vocab_size}")
        if not isinstance(self.num_slots, int) or self.num_slots < 1:
            raise ConfigError(f"sim.num_slots: expected an int >= 1, got {self.num_slots!r}")

    # ---- shapes and tables ---------------------------------------------------------------------
    @property
    def grid(self) -> int:
        return self.model_cfg.image_size // self.model_cfg.patch_size

    @property
    def frags(self) -> sentences.Fragments:
        return sentences.fragments()


    # ---- init ------------------------------------------------------------------------------------
    def init_params(self, key: jax.Array) -> dict:
        """{"model": models.arms_model params, "decision": decision params, "action_q01"/"action_q99" f32[14]}.

        The flow chunk is in quantile-normalised units: joints = (y + 1) / 2 * (q99 - q01) + q01
        (identity for the defaults -1 / 1; a trained checkpoint stores its dataset's quantiles).
        """
        k1, k2 = jax.random.split(key)
        return {"model": arms_model.init(k1, self.model_cfg), "decision": decision.init(k2, self.model_cfg),
                "action_q01": -jnp.ones((14,), jnp.float32), "action_q99": jnp.ones((14,), jnp.float32)}

    def init_state(self, key: jax.Array, home14: Any, switches: Optional[Switches] = None) -> PolicyState:
        """Both arms idle holding `home14` [14], empty memory, no calls yet; the ablations are `switches`
        (unbatched scalars; default: `Switches.of(policy_cfg)`)."""
        pc, mc = self.policy_cfg, self.model_cfg
        sw = Switches.of(pc) if switches is None else switches
        home14 = jnp.asarray(home14, jnp.float32)
        z2 = lambda v, d=jnp.int32: jnp.full((NUM_ARMS,), v, d)  # noqa: E731
        s = self.num_slots
        return PolicyState(
            memory=memory_lib.init(pc.memory_capacity, len(oracle.VERB_OF_DEST), len(objects.CLASS_NAMES),
                                   sw.memory_mode),
            switches=sw, gate_on=jnp.zeros((NUM_INSTR,), bool), collision=jnp.zeros((), bool),
            arm_open=z2(False, bool), arm_slot=z2(-1), arm_uid=z2(-1), arm_dest=z2(-1), arm_mode=z2(WITHHOLD),
            arm_hold=z2(False, bool), forced_hold=z2(False, bool), ran_out=z2(False, bool), idle_ticks=z2(0),
            echo=jnp.zeros((), bool), idle_asks=jnp.int32(0), cmd_id=z2(0),
            queue=jnp.broadcast_to(_arm_cols(home14)[:, None], (NUM_ARMS, mc.action_horizon, 7)),
            queue_idx=z2(mc.action_horizon),
            expert=expert.expert_init(self.scene, home14) if pc.executor == "skill" else None,
            recall_slot=jnp.int32(-1), recall_served=jnp.zeros((), bool), recall_uid=jnp.int32(-1),
            last_action=home14, key=key, backbone_calls=jnp.int32(0), ticks=jnp.int32(0),
            decision={"mode": jnp.zeros((NUM_ARMS, len(heads.ARM_MODES))),
                      "slot": jnp.zeros((NUM_ARMS, s + 1)), "dest": jnp.zeros((NUM_ARMS, decision.NUM_DEST))})

    # ---- 1. perceive -----------------------------------------------------------------------------
    def _images(self, rgb: jax.Array, seg: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Head frame -> (cameras [Ncam, S, S, 3] u8 (head in slot 0), cam_mask [Ncam], seg [S, S])."""
        mc = self.model_cfg
        size = mc.image_size
        h, w = rgb.shape[:2]
        rows, cols = (np.arange(size) * h) // size, (np.arange(size) * w) // size  # nearest resample
        head = rgb[rows][:, cols]
        cams = jnp.zeros((mc.num_cameras, size, size, 3), rgb.dtype).at[0].set(head)
        return cams, jnp.arange(mc.num_cameras) == 0, seg[rows][:, cols]

    def perceive(self, params: dict, ps: PolicyState, obs: PolicyObs) -> tuple[PolicyState, dict]:
        """Every-tick modules. Returns (state with memory / gate / recall updated, percept dict)."""
        pc, mc = self.policy_cfg, self.model_cfg
        mp = params["model"]
        cams, cam_mask, seg = self._images(obs.rgb, obs.seg)
        vis, vmask = arms_model.encode_images(mp, mc, cams, cam_mask)

        # gate: one binary decision per spoken guard
        guard = obs.instr_spoken & (obs.instr_ids[:, TAG_POS] == tok.GUARD)
        gate_logit = arms_model.gate_logits(mp, mc, vis, vmask, obs.instr_ids, obs.instr_mask)
        gate_prob = jax.nn.sigmoid(gate_logit)
        on = (gate_prob > pc.gate_threshold) & guard
        t = obs.teacher
        if t is not None:
            on = jnp.where(t.use_gate, t.trigger & guard, on)
        fire = on & ~ps.gate_on

        # embodied-state head; switched off (w/o embodied-state) it still runs and every output is zero
        sw = ps.switches
        st = arms_model.state_logits(mp, mc, vis, vmask, obs.proprio)
        prim_logits, coll_logit = st["primitive"], st["collision"]
        primitive = jnp.argmax(prim_logits, -1).astype(jnp.int32)
        collision = coll_logit > 0.0
        if t is not None:
            primitive = jnp.where(t.use_state, t.primitive, primitive)
            collision = jnp.where(t.use_state, t.collision, collision)
        on_es = sw.embodied_state
        prim_logits, coll_logit = jnp.where(on_es, prim_logits, 0.0), jnp.where(on_es, coll_logit, 0.0)
        primitive, collision = jnp.where(on_es, primitive, 0), collision & on_es

        # the robot's completions -> memory; flow arms close their task on completion
        mem = memory_lib.write_events(ps.memory, obs.done_valid, obs.done_dest, obs.done_uid, obs.done_class,
                                      obs.t)
        finished = obs.done_valid & ps.arm_open if pc.executor == "flow" else jnp.zeros((NUM_ARMS,), bool)

        # recall: the newest recall instruction queries memory until its object is served
        q_all = obs.instr_query
        new_recall = obs.instr_new & q_all.active
        slot_idx = jnp.arange(NUM_INSTR)
        recall_slot = jnp.where(new_recall.any(), jnp.max(jnp.where(new_recall, slot_idx, -1)), ps.recall_slot)
        served = jnp.where(new_recall.any(), False, ps.recall_served
                           | (obs.done_valid & (obs.done_uid == ps.recall_uid) & (ps.recall_uid >= 0)).any())
        r = jnp.maximum(recall_slot, 0)
        q = memory_lib.Query(verb=q_all.verb[r], obj_class=q_all.obj_class[r], arm=q_all.arm[r], k=q_all.k[r],
                             from_last=q_all.from_last[r], active=q_all.active[r] & (recall_slot >= 0) & ~served)
        rec = memory_lib.retrieve(mem, q)
        mem = memory_lib.pin(memory_lib.clear_pins(mem), q, on=q.active)  # consolidation keeps the answer
        recall_uid = jnp.where(rec.matched & q.active, rec.obj_id, -1).astype(jnp.int32)

        wake = {"gate": fire.any(), "instr": (obs.instr_new & obs.instr_spoken).any(),
                "queue": (ps.ran_out | finished).any() & obs.instr_spoken.any(),
                "idle": ((~ps.arm_open & (ps.idle_ticks >= pc.withhold_ticks)).any() & obs.instr_spoken.any()
                         & (pc.withhold_ticks > 0) & (ps.idle_asks < pc.withhold_retries)),
                # what a new object or instruction makes possible is known a tick later (the camera
                # frame shows an object placed at tick t from t + 1 on, and its pose settles then):
                # a decision made on the event is asked once more on the next tick
                "echo": ps.echo & pc.echo_wake,
                "collision": (collision != ps.collision) & ps.arm_open.any() & sw.embodied_state,
                "stride": (ps.ticks % jnp.maximum(sw.backbone_stride, 1) == 0) & (sw.backbone_stride > 0)}
        ps = dataclasses.replace(ps, memory=mem, gate_on=on, collision=collision,
                                 echo=fire.any() | (obs.instr_new & obs.instr_spoken).any(),
                                 arm_open=ps.arm_open & ~finished, ran_out=ps.ran_out | finished,
                                 recall_slot=recall_slot.astype(jnp.int32), recall_served=served,
                                 recall_uid=recall_uid)
        percept = {"vis": vis, "vmask": vmask, "seg": seg, "gate_logit": gate_logit, "gate_prob": gate_prob,
                   "guard": guard, "fire": fire, "primitive_logits": prim_logits, "collision_logit": coll_logit,
                   "primitive": primitive, "query": q, "recall": rec, "wake_reasons": wake,
                   "wake": jnp.any(jnp.stack(list(wake.values())))}
        return ps, percept

    # ---- 2. decide (the backbone) ------------------------------------------------------------------
    def context(self, params: dict, ps: PolicyState, obs: PolicyObs, p: dict) -> tuple[context.Context, int]:
        """The backbone's context and the static offset of the object tokens in it."""
        pc, mc = self.policy_cfg, self.model_cfg
        p_head = mc.num_patches
        obj, obj_mask, _ = decision.object_tokens(params["decision"], p["vis"][:p_head], p["seg"], obs.slot_uid,
                                                  ps.recall_uid, self.grid)
        digits = tok.BYTE_OFFSET + ord("1") + jnp.arange(NUM_INSTR, dtype=jnp.int32)
        gate_ids = jnp.stack([jnp.full((NUM_INSTR,), tok.GATE, jnp.int32), digits], axis=1)  # "<gate>1" ...
        segs = [context.embed_segment(p["vis"], p["vmask"], context.SEG_IMAGE),
                context.embed_segment(obj.astype(p["vis"].dtype), obj_mask, context.SEG_IMAGE),
                context.instruction_segment(obs.instr_ids, obs.instr_mask),
                context.text_segment(gate_ids, jnp.broadcast_to(ps.gate_on[:, None], gate_ids.shape),
                                     context.SEG_GATE),
                context.state_segment(p["primitive"], jnp.full((NUM_ARMS,), -1), ps.collision,
                                      pc.state_sentence_len, self.frags),
                context.memory_segment(ps.memory, p["query"], pc.memory_sentence_len, pc.memory_sentence_items,
                                       self.frags)]
        sw = ps.switches
        ctx = context.build(segs, ablate=context.policy_ablation(sw.memory_mode, sw.embodied_state))
        return ctx, p["vis"].shape[0]

    def decide(self, params: dict, ps: PolicyState, obs: PolicyObs, p: dict) -> PolicyState:
        """One backbone call: context -> prefix -> decision heads (+ flow chunk) -> latch per-arm work."""
        pc, mc = self.policy_cfg, self.model_cfg
        mp = params["model"]
        ctx, obj_start = self.context(params, ps, obs, p)
        x = jnp.where(ctx.use_embed[:, None], ctx.embeds.astype(mc.compute_dtype),
                      arms_model.embed_tokens(mp, mc, ctx.tokens))
        prefix_out, kv = arms_model.prefix_forward(mp, mc, x, ctx.mask)
        key, k_noise = jax.random.split(ps.key)
        if pc.executor == "flow":
            noise = jax.random.normal(k_noise, (mc.action_horizon, mc.action_pad_dim), mc.acc_dtype)
            chunk = flow.euler_sample(lambda xt, tt: arms_model.velocity(mp, mc, xt, tt, kv, ctx.mask), noise,
                                      mc.flow_steps)[:, :mc.action_dim]
            chunk = (chunk + 1.0) / 2.0 * (params["action_q99"] - params["action_q01"]) + params["action_q01"]
        else:
            chunk = jnp.zeros((mc.action_horizon, mc.action_dim), jnp.float32)
        mode_logits = arms_model.mode_logits(mp, prefix_out, ctx.mask)
        slot_logits, obj, pooled = decision.pointer_logits(params["decision"], prefix_out, ctx.mask, obj_start,
                                                           obs.slot_uid >= 0)
        mode = jnp.argmax(mode_logits, -1).astype(jnp.int32)
        slot = decision.slot_of_choice(jnp.argmax(slot_logits, -1), self.num_slots)
        t = obs.teacher
        if t is not None:
            mode, slot = jnp.where(t.use_decision, t.mode, mode), jnp.where(t.use_target, t.slot, slot)
        # the destination is read for the target actually taken
        dest_logits = decision.destination_logits(params["decision"], obj, pooled, slot)
        dest = jnp.argmax(dest_logits, -1).astype(jnp.int32)
        if t is not None:
            dest = jnp.where(t.use_target, t.dest, dest)
        ps = self._latch(ps, obs, mode, slot, dest, mode_logits, chunk)
        w = p["wake_reasons"]
        only_idle = w["idle"] & ~jnp.any(jnp.stack([v for k, v in w.items() if k != "idle"]))
        return dataclasses.replace(ps, key=key, backbone_calls=ps.backbone_calls + 1,
                                   idle_ticks=jnp.zeros_like(ps.idle_ticks),
                                   idle_asks=jnp.where(only_idle, ps.idle_asks + 1, 0).astype(jnp.int32),
                                   decision={"mode": mode_logits, "slot": slot_logits, "dest": dest_logits})

    def _latch(self, ps: PolicyState, obs: PolicyObs, mode, slot, dest, mode_logits, chunk) -> PolicyState:
        """Apply per-arm decisions: begin on a free arm latches its target; withhold holds; continue resumes."""
        pc, mc = self.policy_cfg, self.model_cfg
        has_target = (slot >= 0) & (obs.slot_uid[jnp.maximum(slot, 0)] >= 0)
        begin = (mode == BEGIN) & ~ps.arm_open & (has_target | (pc.executor == "flow"))
        # hard interrupt: serial execution, one new task at a time, and it stops the other arm
        hard = ps.switches.hard_interrupt
        first = jnp.argmax(mode_logits[:, BEGIN])
        begin = begin & ~(hard & begin.all() & (jnp.arange(NUM_ARMS) != first))
        forced = ps.forced_hold | (hard & begin[::-1] & ps.arm_open)
        cont = (mode == CONTINUE) & ps.arm_open
        is_open = ps.arm_open | begin
        hold = jnp.where(mode == WITHHOLD, True, jnp.where(cont | begin, False, ps.arm_hold)) & is_open
        reload = begin | (cont & (ps.queue_idx >= mc.action_horizon))
        cols = jnp.moveaxis(_arm_cols(chunk), 1, 0)                                  # [2, H, 7]
        return dataclasses.replace(
            ps, arm_open=is_open, arm_slot=jnp.where(begin, slot, ps.arm_slot),
            arm_uid=jnp.where(begin, obs.slot_uid[jnp.maximum(slot, 0)], ps.arm_uid),
            arm_dest=jnp.where(begin, dest, ps.arm_dest), arm_mode=mode, arm_hold=hold, forced_hold=forced,
            cmd_id=ps.cmd_id + begin.astype(jnp.int32),
            queue=jnp.where(reload[:, None, None], cols.astype(ps.queue.dtype), ps.queue),
            queue_idx=jnp.where(reload, 0, ps.queue_idx))

    # ---- 3. act --------------------------------------------------------------------------------------
    def act(self, ps: PolicyState, obs: PolicyObs, p: dict) -> tuple[jax.Array, PolicyState, dict]:
        """Advance each arm's queue one tick. Returns (action f32[14], state, {"primitive", "paused", "plan",
        "intended_plan"}): plan f32[H,14] is the motion executed (a paused arm holds its pose), intended_plan
        the motion before any pause, the one a collision label is about (as the oracle's)."""
        pc, mc = self.policy_cfg, self.model_cfg
        paused = ps.arm_open & (ps.arm_hold | ps.forced_hold)
        last = _arm_cols(ps.last_action)
        if pc.executor == "flow":
            h = mc.action_horizon
            running = ps.arm_open & (ps.queue_idx < h) & ~paused
            target = jnp.take_along_axis(ps.queue, jnp.minimum(ps.queue_idx, h - 1)[:, None, None], 1)[:, 0]
            act7 = jnp.where(running[:, None], target, last)
            idx = ps.queue_idx + running.astype(jnp.int32)
            ran_out = running & (idx >= h)
            plan = jnp.broadcast_to(act7.reshape(14), (h, 14))
            intended = plan
            ps = dataclasses.replace(ps, queue_idx=idx, ran_out=ran_out)
            primitive = p["primitive"]
        else:
            if obs.world is None:
                raise ConfigError("policy.executor: 'skill' needs obs.world (observe(..., with_world=True))")
            model, data, rest_h = obs.world
            dest, slot = jnp.maximum(ps.arm_dest, 0), jnp.maximum(ps.arm_slot, 0)
            # the oracle's containment rule (rest heights), so drops alternate halves as its demos do
            contain = facts.containment(self.scene, data, obs.slot_uid >= 0, rest_h)
            drops = [oracle.drop_targets(self.scene, a, slot[a], dest[a], contain) for a in range(NUM_ARMS)]
            cmds = expert.stack_commands(*(expert.command(
                slot[a], drops[a][0], cmd_id=ps.cmd_id[a], active=ps.arm_open[a], verb=dest[a],
                target_axis=drops[a][1]) for a in range(NUM_ARMS)))
            action, new_ex, einfo = expert.expert_step(self.scene, model, data, ps.expert, cmds,
                                                       oracle.OracleConfig().expert)
            keep = lambda old, new: jnp.where(paused.reshape((2,) + (1,) * (old.ndim - 1)), old, new)  # noqa
            new_ex = dataclasses.replace(new_ex, arms=jax.tree.map(keep, ps.expert.arms, new_ex.arms))
            act7 = jnp.where(paused[:, None], last, _arm_cols(action))
            finished = ps.arm_open & ~new_ex.arms.busy & ~paused
            intended = einfo["plan"]
            plan = jnp.where(jnp.repeat(paused, 7), ps.last_action, intended)
            primitive = jnp.where(paused, 0, einfo["primitive"])
            ps = dataclasses.replace(ps, expert=new_ex, arm_open=ps.arm_open & ~finished, ran_out=finished)
        # a hard interrupt lasts until the interrupting arm's task closes
        forced = ps.forced_hold & ps.arm_open[::-1]
        action = act7.reshape(14)
        ps = dataclasses.replace(ps, forced_hold=forced, last_action=action, ticks=ps.ticks + 1,
                                 idle_ticks=ps.idle_ticks + (~ps.arm_open).astype(jnp.int32))
        return action, ps, {"primitive": primitive, "paused": paused, "plan": plan, "intended_plan": intended}

    # ---- the tick -------------------------------------------------------------------------------------
    def _info(self, ps: PolicyState, p: dict, called: jax.Array, executed: dict) -> dict:
        rec: memory_lib.Recall = p["recall"]
        return {
            "gate_logit": p["gate_logit"], "gate_prob": p["gate_prob"], "gate_on": ps.gate_on, "gate_fire": p["fire"],
            "guard_active": p["guard"], "primitive_logits": p["primitive_logits"],
            "collision_logit": p["collision_logit"], "primitive": p["primitive"], "collision": ps.collision,
            "memory_scores": rec.scores, "recall_uid": ps.recall_uid, "recall_found": rec.found,
            "recall_active": p["query"].active, "memory_valid": ps.memory.valid.sum(),
            "memory_writes": ps.memory.n_writes,
            "mode_logits": ps.decision["mode"], "slot_logits": ps.decision["slot"],
            "dest_logits": ps.decision["dest"],
            "arm_mode": ps.arm_mode, "arm_slot": jnp.where(ps.arm_open, ps.arm_slot, -1),
            "arm_uid": jnp.where(ps.arm_open, ps.arm_uid, -1), "arm_dest": jnp.where(ps.arm_open, ps.arm_dest, -1),
            "arm_open": ps.arm_open, "queue_idx": ps.queue_idx, "paused": executed["paused"], "executed_primitive": executed["primitive"],
            "backbone_called": called, "backbone_calls": ps.backbone_calls, "plan": executed["plan"],
            "intended_plan": executed["intended_plan"],
            **{f"wake_{k}": v for k, v in p["wake_reasons"].items()}}

    def step(self, params: dict, ps: PolicyState, obs: PolicyObs) -> tuple[jax.Array, PolicyState, dict]:
        """One tick for one env: (action f32[14], new state, info). Pure; vmap-able."""
        ps, p = self.perceive(params, ps, obs)
        ps = jax.lax.cond(p["wake"], lambda s: self.decide(params, s, obs, p), lambda s: s, ps)
        action, ps, executed = self.act(ps, obs, p)
        return action, ps, self._info(ps, p, p["wake"], executed)

    def batch_step(self, params: dict, ps: PolicyState, obs: PolicyObs) -> tuple[jax.Array, PolicyState, dict]:
        """`step` for a batch (leading axis B on ps and obs), the backbone on the woken envs only.

        No env woken: no backbone at all. Otherwise, with C = policy.decide_chunk < B, the woken
        envs are gathered C at a time (woken first, in env order) and decided chunk by chunk in a
        `lax.while_loop` of ceil(woken / C) trips, then scattered back; with C = 0 or C >= B the
        backbone runs on the whole batch and only the woken envs keep its result.
        """
        ps, p = jax.vmap(self.perceive, in_axes=(None, 0, 0))(params, ps, obs)
        wake = p["wake"]
        B, C = wake.shape[0], self.policy_cfg.decide_chunk
        decide = jax.vmap(self.decide, in_axes=(None, 0, 0, 0))

        def run(s):
            return _tree_where(wake, decide(params, s, obs, p), s)

        def run_chunks(s):
            n = wake.sum()
            trips = -(-B // C)
            order = jnp.argsort(~wake, stable=True)                    # woken envs first, in env order
            order = jnp.concatenate([order, order[:trips * C - B]])     # pad to whole chunks (never written)

            def body(carry):
                i, s = carry
                idx = jax.lax.dynamic_slice_in_dim(order, i * C, C)
                ok = i * C + jnp.arange(C) < n
                take = lambda x: x[idx]  # noqa: E731
                sub = _tree_where(ok, decide(params, jax.tree.map(take, s), jax.tree.map(take, obs),
                                             jax.tree.map(take, p)), jax.tree.map(take, s))
                return i + 1, jax.tree.map(lambda full, d: full.at[idx].set(d), s, sub)
            return jax.lax.while_loop(lambda c: c[0] * C < n, body, (jnp.int32(0), s))[1]
        ps = jax.lax.cond(wake.any(), run_chunks if 0 < C < B else run, lambda s: s, ps)
        action, ps, executed = jax.vmap(self.act)(ps, obs, p)
        return action, ps, jax.vmap(self._info)(ps, p, p["wake"], executed)

    def probe(self, params: dict, ps: PolicyState, obs: PolicyObs) -> dict:
        """Every module's readout for this observation, the backbone included, without executing."""
        ps1, p = self.perceive(params, ps, obs)
        ps2 = self.decide(params, ps1, obs, p)
        return {**self._info(ps2, p, jnp.ones((), bool), {"paused": ps2.arm_open & (ps2.arm_hold | ps2.forced_hold),
                                                          "primitive": p["primitive"],
                                                          "plan": jnp.zeros((0, 14)),
                                                          "intended_plan": jnp.zeros((0, 14))}),
                "decided_mode": jnp.argmax(ps2.decision["mode"], -1),
                "decided_slot": decision.slot_of_choice(jnp.argmax(ps2.decision["slot"], -1), self.num_slots),
                "decided_dest": jnp.argmax(ps2.decision["dest"], -1)}


def make_policy_step(policy: Policy):
    """`policy_step(params, pstate, obs) -> (action, pstate, info)` for this policy (pure, vmap-able)."""
    return policy.step
