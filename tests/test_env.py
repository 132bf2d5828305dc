"""The batched env: jit + vmap + scan, joint-target tracking, place/remove, NaN isolation, bad input."""
from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arms_world as w
from arms_jax.plumbing.errors import ConfigError, SimError
from sim_mjx import objects


@pytest.fixture(scope="module")
def env():
    return w.env()


def test_reset_obs(env):
    s = w.reset()
    assert s.obs["proprio"].shape == (w.BATCH, 14) and s.obs["proprio"].dtype == jnp.float32
    np.testing.assert_allclose(s.obs["proprio"][0], env.scene.home_qpos14, atol=1e-6)
    assert int(s.obs["t"][0]) == 0 and not bool(s.info["slot_present"].any())


def test_scan_tracks_targets_and_counts_ticks(env):
    """A new joint target is approached (position servo), the gripper command closes the fingers."""
    s = w.reset()
    target = env.scene.home_qpos14.copy()
    target[[0, 1, 8, 9]] += [0.3, 0.2, -0.3, 0.2]
    target[[6, 13]] = 0.0
    acts = np.tile(target.astype(np.float32), (w.CHUNK, w.BATCH, 1))
    for _ in range(6):  # 30 ticks = 0.6 s
        s, qpos = w.run_chunk(s, acts)
    assert qpos.shape == (w.CHUNK, w.BATCH, env.scene.model.nq)
    assert int(s.obs["t"][0]) == 6 * w.CHUNK
    p = np.asarray(s.obs["proprio"][0])
    np.testing.assert_allclose(p[[0, 1, 8, 9]], target[[0, 1, 8, 9]], atol=0.03)
    assert p[6] < 0.1 and p[13] < 0.1
    assert int(s.metrics["nan_resets"].sum()) == 0
    # every env got the same action and started equal: results agree across the batch
    np.testing.assert_allclose(np.asarray(s.obs["proprio"]), np.tile(p, (w.BATCH, 1)), atol=1e-5)


def test_place_remove_roundtrip(env):
    sc = env.scene
    s = w.reset()
    cid = objects.class_id("lime")
    c = objects.CLASSES[cid]
    pos = np.tile([0.05, 0.30, c.rest_half_height + 0.001], (w.BATCH, 1))
    pos[1, 0] = -0.05  # per-env position
    quat = np.tile(c.rest_quat, (w.BATCH, 1))
    s = w.place(s, 0, cid, pos, quat)
    assert bool(s.info["slot_present"][:, 0].all()) and int(s.info["slot_class"][1, 0]) == cid
    qa = int(sc.slot_qpos_adr[0])
    np.testing.assert_allclose(s.pipeline_state.qpos[:, qa:qa + 3], pos, atol=1e-6)
    s, _ = w.run_chunk(s, w.home_actions())
    # resting on the table, not moving far: radius of the lime above z = 0
    got = np.asarray(s.pipeline_state.qpos[:, qa:qa + 3])
    np.testing.assert_allclose(got[:, 2], c.size[0], atol=3e-3)
    np.testing.assert_allclose(got[:, :2], pos[:, :2], atol=5e-3)
    model = jax.vmap(env.model_for)(s.info)
    np.testing.assert_allclose(model.geom_size[:, sc.slot_geom[0], 0], c.size[0], rtol=1e-6)
    np.testing.assert_allclose(model.body_mass[:, sc.slot_body[0]], c.mass, rtol=1e-6)
    s = w.remove(s, 0)
    assert not bool(s.info["slot_present"][:, 0].any())
    s, _ = w.run_chunk(s, w.home_actions())
    np.testing.assert_allclose(s.pipeline_state.qpos[:, qa:qa + 3], np.tile(sc.park_pos[0], (w.BATCH, 1)), atol=1e-6)
    assert float(jnp.abs(s.pipeline_state.qvel[:, int(sc.slot_dof_adr[0]):int(sc.slot_dof_adr[0]) + 6]).max()) == 0.0


def test_place_wrong_kind_is_an_error(env):
    s = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(SimError, match=r"place_object: expected a class of kind 'sphere' for slot 0, got 'banana'"):
        env.place_object(s, 0, objects.class_id("banana"), jnp.zeros(3))


def test_nan_in_one_env_resets_only_that_env(env):
    s = w.reset()
    cid = objects.class_id("red_block")
    pos = np.tile([0.0, 0.3, 0.026], (w.BATCH, 1))
    s = w.place(s, 2, cid, pos, np.tile([1.0, 0, 0, 0], (w.BATCH, 1)))
    s, _ = w.run_chunk(s, w.home_actions())
    clean, _ = w.run_chunk(s, w.home_actions())
    qpos = s.pipeline_state.qpos.at[1, 3].set(jnp.nan)
    poisoned = s.replace(pipeline_state=s.pipeline_state.replace(qpos=qpos))
    out, _ = w.run_chunk(poisoned, w.home_actions())
    assert np.asarray(out.metrics["nan_resets"]).tolist() == [0, 1, 0, 0]
    assert np.isfinite(np.asarray(out.pipeline_state.qpos)).all()
    assert not bool(out.info["slot_present"][1].any())  # env 1 back to home with every slot parked
    assert bool(out.info["slot_present"][0, 2])
    for e in (0, 2, 3):
        np.testing.assert_array_equal(np.asarray(out.pipeline_state.qpos[e]), np.asarray(clean.pipeline_state.qpos[e]))
    np.testing.assert_allclose(out.obs["proprio"][1], env.scene.home_qpos14, atol=2e-3)
    assert int(out.obs["t"][1]) == int(clean.obs["t"][1])  # the stream clock keeps running


def test_unknown_policy_and_envs_errors(env):
    from sim_mjx import rollout as ro
    with pytest.raises(ConfigError, match=r"policy: expected one of hold, random, expert, got 'randm'.*'random'"):
        ro.make_policy("randm", env)
    with pytest.raises(ConfigError, match=r"--envs: expected a positive number of envs, got 0"):
        ro.check_envs(0)


def test_batch_not_dividing_devices_names_field():
    """With 2 host devices, --envs 3 cannot be split: the command says so before any compile."""
    code = ("import os; os.environ['XLA_FLAGS']='--xla_force_host_platform_device_count=2';"
            "os.environ['JAX_PLATFORMS']='cpu';"
            "from arms_jax.plumbing.mesh import make_mesh; from sim_mjx.rollout import check_envs;"
            "check_envs(3, make_mesh(), '--envs')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "--envs: expected a positive multiple of the device count 2, got 3" in r.stderr


@pytest.mark.slow
def test_rollout_command_writes_video_and_summary(tmp_path):
    import cv2

    from arms_jax.cli import main
    from arms_jax.plumbing.metrics_log import read_jsonl
    out = tmp_path / "ro"
    assert main(["rollout", "--envs", "2", "--ticks", "10", "--chunk", "5", "--policy", "random",
                 "--video-envs", "2", "--width", "160", "--height", "120", "--out", str(out)]) == 0
    cap = cv2.VideoCapture(str(out / "rollout.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 320
    (rec,) = list(read_jsonl(out / "summary.jsonl"))
    assert rec["ticks"] == 10 and rec["envs"] == 2 and rec["nan_resets"] == 0 and rec["ticks_per_s"] > 0


def test_rollout_command_bad_policy(tmp_path, capsys):
    from arms_jax.cli import main
    assert main(["rollout", "--envs", "2", "--ticks", "5", "--policy", "expret", "--out", str(tmp_path)]) == 1
    assert "policy: expected one of hold, random, expert, got 'expret'" in capsys.readouterr().err


def test_camera_hook_in_obs():
    """With sim.camera the obs carry rgb/depth of the configured size, the segmentation goes to info."""
    pytest.importorskip("sim_mjx.camera")
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    base = w.env()
    cfg = SimConfig(num_slots=4, camera=True, camera_width=24, camera_height=16)
    env = DualArmEnv(cfg)
    s = env.reset(jax.random.PRNGKey(0))
    assert s.obs["rgb"].shape == (16, 24, 3) and s.obs["rgb"].dtype == jnp.uint8
    assert s.obs["depth"].shape == (16, 24) and s.info["obj_id"].shape == (16, 24)
    assert int(np.asarray(s.obs["rgb"]).std() > 0)  # an image, not a constant fill
    assert "rgb" not in base.reset(jax.random.PRNGKey(0)).obs


def test_warp_impl_steps_under_vmap_and_resets_only_the_nan_env():
    """impl="warp" (MJX-Warp, on the CPU where no GPU is present): the batched env steps under
    vmap + scan, a NaN env is reset alone (the others' physics bit-equal to an unpoisoned run),
    and a resting block tracks the JAX impl's trajectory."""
    from sim_mjx.config import SimConfig
    from sim_mjx.env import DualArmEnv
    w.warp_model_or_skip(w.env().scene.model)    # the same MJCF as a num_slots=4 warp env's
    wenv = DualArmEnv(SimConfig(num_slots=4, impl="warp"))
    cid = objects.class_id("red_block")
    pos = np.tile([0.0, 0.3, 0.026], (w.BATCH, 1)).astype(np.float32)
    quat = np.tile([1.0, 0, 0, 0], (w.BATCH, 1)).astype(np.float32)

    @jax.jit
    def run(states, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(wenv.step)(s, a), None), states, actions)[0]
    s = jax.jit(jax.vmap(wenv.reset))(jax.random.split(jax.random.PRNGKey(0), w.BATCH))
    s = jax.jit(jax.vmap(wenv.place_object, in_axes=(0, None, None, 0, 0)))(s, 2, cid, pos, quat)
    acts = jnp.asarray(w.home_actions())
    s = run(s, acts)
    clean = run(s, acts)
    poisoned = s.replace(pipeline_state=s.pipeline_state.replace(qpos=s.pipeline_state.qpos.at[1, 3].set(jnp.nan)))
    out = run(poisoned, acts)
    assert np.asarray(out.metrics["nan_resets"]).tolist() == [0, 1, 0, 0]
    assert np.isfinite(np.asarray(out.pipeline_state.qpos)).all()
    assert not bool(out.info["slot_present"][1].any()) and bool(out.info["slot_present"][0, 2])
    for e in (0, 2, 3):
        np.testing.assert_array_equal(np.asarray(out.pipeline_state.qpos[e]), np.asarray(clean.pipeline_state.qpos[e]))
    np.testing.assert_allclose(out.obs["proprio"][1], wenv.scene.home_qpos14, atol=2e-3)
    # the same two chunks in the JAX impl: the arms hold home, the block rests (float32, two solvers)
    js = w.reset()
    js = w.place(js, 2, cid, pos, quat)
    js, _ = w.run_chunk(js, w.home_actions())
    js, _ = w.run_chunk(js, w.home_actions())
    np.testing.assert_allclose(np.asarray(clean.pipeline_state.qpos), np.asarray(js.pipeline_state.qpos), atol=1e-3)
