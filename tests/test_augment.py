"""Training-time image augmentation (train/augment.py): identity at strength 0, shapes and codes
kept, one geometric grid for rgb and seg and for every frame of a window, independent draws per
sample, closed forms (crop + resize of a ramp, a 90-degree turn, colour factors on flat images),
and the train step: deterministic for its key, augmenting only where it trains."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax import config
from arms_jax.plumbing import mesh as mesh_lib
from arms_jax.plumbing.errors import ConfigError
from tests.train_fixtures import make_dataset, tiny_cfg
from train import augment as A
from train import batch as B
from train import dataset as ds
from train import step as step_lib
from train.config import TrainConfig
from train.data import Loader
from train.loop import dataset_stats

H = W = 32
ON = TrainConfig(augment=True)
ZERO = dataclasses.replace(ON, augment_crop=1.0, augment_rotate=0.0, augment_brightness=0.0,
                           augment_contrast=0.0, augment_saturation=0.0)
GEOMETRIC = dataclasses.replace(ON, augment_crop=0.5, augment_rotate=20.0, augment_brightness=0.0,
                                augment_contrast=0.0, augment_saturation=0.0)


def _random_batch(b: int = 4, f: int = 2, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"rgb": jnp.asarray(rng.integers(0, 256, (b, f, H, W, 3), dtype=np.uint8)),
            "seg": jnp.asarray(rng.integers(-3, 8, (b, f, H, W)).astype(np.int16)),
            "proprio": jnp.asarray(rng.normal(size=(b, 14)).astype(np.float32))}


def _ramp_batch(b: int, f: int) -> dict:
    """rgb channel 0 = 8 * row, channel 1 = 8 * col (linear: bilinear sampling returns 8 * the
    sampled coordinate); seg = row * W + col (nearest sampling returns the pixel it took)."""
    r, c = np.mgrid[:H, :W]
    rgb = np.stack([8 * r, 8 * c, np.full_like(r, 50)], -1).astype(np.uint8)
    seg = (r * W + c).astype(np.int16)
    return {"rgb": jnp.asarray(np.broadcast_to(rgb, (b, f, H, W, 3)).copy()),
            "seg": jnp.asarray(np.broadcast_to(seg, (b, f, H, W)).copy())}


_aug = jax.jit(A.augment_batch, static_argnums=0)


def test_strength_zero_is_the_identity_bit_for_bit_and_off_is_untouched():
    b = _random_batch()
    out = _aug(ZERO, jax.random.PRNGKey(3), b)
    for k in b:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(b[k]))
    off = dataclasses.replace(ON, augment=False)
    assert A.augment_batch(off, jax.random.PRNGKey(3), b) is b


def test_shapes_dtypes_and_ranges_are_kept():
    b = _random_batch()
    out = _aug(ON, jax.random.PRNGKey(1), b)
    assert set(out) == set(b)
    for k in b:
        assert out[k].shape == b[k].shape and out[k].dtype == b[k].dtype
    np.testing.assert_array_equal(np.asarray(out["proprio"]), np.asarray(b["proprio"]))
    assert not np.array_equal(np.asarray(out["rgb"]), np.asarray(b["rgb"]))
    seg_in, seg_out = np.asarray(b["seg"]), np.asarray(out["seg"])
    for i in range(seg_in.shape[0]):  # nearest sampling: only codes of that sample's own frames
        assert set(np.unique(seg_out[i])) <= set(np.unique(seg_in[i]))


def test_rgb_and_seg_share_one_grid_and_every_frame_of_a_window_too():
    """Bilinear on the ramp recovers the sampled coordinate c (to the u8 rounding: 1/16 px); nearest
    on the index image returns round(c): they differ by at most 0.5 + 1/16 px on both axes."""
    out = _aug(GEOMETRIC, jax.random.PRNGKey(7), _ramp_batch(6, 3))
    rgb, seg = np.asarray(out["rgb"]).astype(np.float64), np.asarray(out["seg"]).astype(np.int64)
    assert np.abs(rgb[..., 0] / 8 - seg // W).max() <= 0.5 + 1 / 16 + 1e-9
    assert np.abs(rgb[..., 1] / 8 - seg % W).max() <= 0.5 + 1 / 16 + 1e-9
    assert np.abs(rgb[..., 1] / 8 - np.arange(W)).max() > 2      # the grid really moved
    for f in range(1, 3):                                        # frames of a sample: one grid
        np.testing.assert_array_equal(rgb[:, f], rgb[:, 0])
        np.testing.assert_array_equal(seg[:, f], seg[:, 0])
    # with colour jitter on, identical frames still come out identical (one colour draw a window)
    b = _random_batch(4, 1)
    same = {k: jnp.repeat(b[k], 3, axis=1) for k in ("rgb", "seg")}
    out = _aug(ON, jax.random.PRNGKey(2), same)
    for f in range(1, 3):
        np.testing.assert_array_equal(np.asarray(out["rgb"][:, f]), np.asarray(out["rgb"][:, 0]))


def test_a_window_keeps_its_frame_differences_under_a_geometric_draw():
    """Frame k = frame 0 + 10 k on channel 2: bilinear weights sum to 1, so the offset survives."""
    b = _ramp_batch(3, 3)
    rgb = np.asarray(b["rgb"]).copy()
    rgb[:, :, :, :, 2] = 50 + 10 * np.arange(3)[None, :, None, None]
    out = np.asarray(_aug(GEOMETRIC, jax.random.PRNGKey(5), dict(b, rgb=jnp.asarray(rgb)))["rgb"]).astype(int)
    for k in range(3):
        np.testing.assert_array_equal(out[:, k, ..., 2], 50 + 10 * k)


def test_samples_get_independent_draws():
    b = _random_batch(1, 1)
    same = {k: jnp.repeat(v, 5, axis=0) for k, v in b.items()}
    out = np.asarray(_aug(ON, jax.random.PRNGKey(0), same)["rgb"])
    for i in range(5):
        for j in range(i):
            assert not np.array_equal(out[i], out[j])
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    d = jax.vmap(lambda k: A.draw(ON, k, H, W))(keys)
    s = np.asarray(d.scale)
    assert np.all(s >= np.sqrt(ON.augment_crop) - 1e-6) and np.all(s <= 1.0)
    # the crop window stays inside the frame
    assert np.all(np.abs(np.asarray(d.cx)) <= (1 - s) * W / 2 + 1e-5)
    assert np.all(np.abs(np.asarray(d.cy)) <= (1 - s) * H / 2 + 1e-5)
    assert np.abs(np.asarray(d.angle)).max() <= np.deg2rad(ON.augment_rotate) + 1e-6
    assert np.abs(np.asarray(d.angle)).max() > 0.8 * np.deg2rad(ON.augment_rotate)
    for name, strength in (("brightness", ON.augment_brightness), ("contrast", ON.augment_contrast),
                           ("saturation", ON.augment_saturation)):
        v = np.asarray(getattr(d, name))
        assert np.all(np.abs(v - 1) <= strength + 1e-6) and np.std(v) > strength / 4


def test_crop_and_resize_of_a_ramp_in_closed_form():
    """Half the side, centre moved 4 px right: output col j samples x = 0.5 (j + 0.5 - 16) + 4 + 15.5
    = 0.5 j + 11.75, so the ramp 8 x reads 4 j + 94 (row i: 4 i + 62), exactly."""
    b = _ramp_batch(1, 1)
    d = A.identity_draw()._replace(scale=jnp.float32(0.5), cx=jnp.float32(4.0))
    rgb, seg = A.apply(d, b["rgb"][0], b["seg"][0])
    rgb = np.asarray(rgb[0]).astype(int)
    j, i = np.arange(W), np.arange(H)
    np.testing.assert_array_equal(rgb[..., 1], np.broadcast_to(4 * j + 94, (H, W)))
    np.testing.assert_array_equal(rgb[..., 0], np.broadcast_to((4 * i + 62)[:, None], (H, W)))
    np.testing.assert_array_equal(rgb[..., 2], 50)


def test_a_quarter_turn_is_numpy_rot90():
    """Positive angles turn the content counter-clockwise as displayed (row 0 at the top)."""
    b = _random_batch(1, 1)
    d = A.identity_draw()._replace(angle=jnp.float32(np.pi / 2))
    rgb, seg = A.apply(d, b["rgb"][0], b["seg"][0])
    np.testing.assert_array_equal(np.asarray(rgb[0]), np.rot90(np.asarray(b["rgb"][0, 0])))
    np.testing.assert_array_equal(np.asarray(seg[0]), np.rot90(np.asarray(b["seg"][0, 0])))


def test_colour_factors_in_closed_form():
    flat = jnp.full((1, 4, 4, 3), 100, jnp.uint8)
    d = A.identity_draw()
    out = lambda **kw: np.asarray(A.apply(d._replace(**{k: jnp.float32(v) for k, v in kw.items()}), flat)[0])  # noqa: E731
    np.testing.assert_array_equal(out(brightness=1.37), 137)      # round(100 * 1.37)
    np.testing.assert_array_equal(out(brightness=3.0), 255)       # clipped, not wrapped
    np.testing.assert_array_equal(out(contrast=0.2), 100)         # a flat image is its own mean
    np.testing.assert_array_equal(out(saturation=1.8), 100)       # a grey image has no colour
    two = jnp.asarray(np.array([0, 200], np.uint8)[None, None, :, None].repeat(3, -1))   # mean grey 100
    np.testing.assert_array_equal(np.asarray(A.apply(d._replace(contrast=jnp.float32(0.5)), two)[0])[0, 0, :, 0],
                                  [50, 150])
    red = jnp.asarray(np.array([200, 0, 0], np.uint8)[None, None, None])                 # grey 59.8
    np.testing.assert_array_equal(np.asarray(A.apply(d._replace(saturation=jnp.float32(0.0)), red)[0]).ravel(),
                                  [60, 60, 60])


def test_config_fields_override_from_strings_and_are_range_checked():
    cfg = config.override(config.preset("tiny"), {"train.augment": "on", "train.augment_rotate": "3",
                                                  "train.augment_crop": "0.8"})
    assert cfg.train.augment is True and cfg.train.augment_rotate == 3.0 and cfg.train.augment_crop == 0.8
    args = config.parse_override_args(["--train.augment", "off", "--train.augment_saturation=0.2"])
    cfg = config.override(cfg, args)
    assert cfg.train.augment is False and cfg.train.augment_saturation == 0.2
    assert not config.preset("tiny").train.augment                     # the tests' and the demo's preset
    assert all(config.preset(p).train.augment for p in ("compact", "small", "base", "pi05"))
    with pytest.raises(ConfigError, match="train.augment_crop"):
        config.override(cfg, {"train.augment_crop": "1.5"})
    with pytest.raises(ConfigError, match="train.augment_brightness"):
        config.override(cfg, {"train.augment_brightness": "-0.1"})


# ----------------------------------------------------------------------------- the train step

@pytest.fixture(scope="module")
def step_setup(tmp_path_factory):
    data = make_dataset(tmp_path_factory.mktemp("aug_data"))
    cfg = tiny_cfg()
    with Loader(data, cfg.data, batch_size=4, seed=3) as loader:
        batch = next(loader)
        tables = B.make_tables(loader.vocab, cfg.policy, cfg.model, B.num_slots_of(loader.spec()))
    stats = dataset_stats(data, ds.load_index(data), 1000)
    mesh = mesh_lib.make_mesh(1, jax.devices()[:1])
    state = step_lib.init_state(B.init_params(tables, jax.random.PRNGKey(0), stats["action"]),
                                step_lib.make_optimizer(cfg.train))

    def steps_for(augment: bool) -> step_lib.Steps:
        tcfg = dataclasses.replace(cfg.train, augment=augment)
        return step_lib.make_steps(cfg.model, tcfg, tables, mesh, state)
    return steps_for, state, step_lib.put_batch(batch, mesh), step_lib.put_norm(stats, mesh)


def test_train_step_augments_deterministically_and_evaluate_never(step_setup, monkeypatch):
    """One compiled step (augmentation on): the same state and batch give the same step; the step's
    trace augments the batch under a key of its own, and the evaluation step's trace never does."""
    steps_for, state, batch, norm = step_setup
    calls = []
    real = A.augment_batch

    def spy(cfg, key, b):
        calls.append(bool(cfg.augment))
        return real(cfg, key, b)
    monkeypatch.setattr(A, "augment_batch", spy)
    on = steps_for(True)
    run = lambda: on.train(jax.tree.map(jnp.copy, state), batch, norm)[1]  # noqa: E731
    a, b = run(), run()
    assert calls == [True]                                   # traced once, with augmentation on
    assert np.isfinite(float(a["total"]))
    for k in a:                                              # the same key: the same step
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))

    def refuse(*_):
        raise AssertionError("the evaluation step augmented its batch")
    monkeypatch.setattr(A, "augment_batch", refuse)
    on.evaluate.lower(state.params, batch, norm, jax.random.PRNGKey(1))   # traced only, not compiled


@pytest.mark.slow  # four more compilations of the tiny policy's steps (~80 s on 2 loaded cores)
def test_augmented_images_reach_the_loss_and_validation_reads_them_as_they_are(step_setup):
    steps_for, state, batch, norm = step_setup
    on, off = steps_for(True), steps_for(False)
    a = on.train(jax.tree.map(jnp.copy, state), batch, norm)[1]
    c = off.train(jax.tree.map(jnp.copy, state), batch, norm)[1]
    assert float(a["gate"]) != float(c["gate"])
    key = jax.random.PRNGKey(1)
    ev_on, ev_off = on.evaluate(state.params, batch, norm, key), off.evaluate(state.params, batch, norm, key)
    for k in ev_on:
        np.testing.assert_array_equal(np.asarray(ev_on[k]), np.asarray(ev_off[k]))
