"""Flow matching: time distribution, interpolation, and the Euler sampler on a known 2-D target."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from models import flow

# Target: a 2-component Gaussian mixture in 2-D.
WEIGHTS = np.array([0.3, 0.7])
MEANS = np.array([[-1.5, 0.5], [1.0, -0.5]])
COVS = np.array([[[0.20, 0.05], [0.05, 0.10]], [[0.10, -0.03], [-0.03, 0.15]]])


def gmm_velocity(x, t):
    """Exact flow velocity E[noise - a | x_t = x] for x_t = t*noise + (1-t)*a, a ~ the mixture.

    Given component k, x_t ~ N((1-t) mu_k, C_k = t^2 I + (1-t)^2 S_k) and
    E[noise - a | x, k] = (t I - (1-t) S_k) C_k^-1 (x - (1-t) mu_k) - mu_k;
    components are weighted by their posterior given x.
    """
    eye = jnp.eye(2)
    logr, vs = [], []
    for w, mu, s in zip(WEIGHTS, MEANS, COVS):
        c = t ** 2 * eye + (1 - t) ** 2 * s
        d = x - (1 - t) * mu
        sol = jnp.linalg.solve(c, d)
        logr.append(jnp.log(w) - 0.5 * d @ sol - 0.5 * jnp.linalg.slogdet(c)[1])
        vs.append((t * eye - (1 - t) * s) @ sol - mu)
    r = jax.nn.softmax(jnp.stack(logr))
    return (r[:, None] * jnp.stack(vs)).sum(0)


@pytest.fixture(scope="module")
def sampler():
    return jax.jit(jax.vmap(lambda z, n: flow.euler_sample(gmm_velocity, z, n), in_axes=(0, None)),
                   static_argnums=1)


def _moments(x, comp_of):
    out = []
    for k in range(2):
        xs = x[comp_of == k]
        out.append((len(xs) / len(x), xs.mean(0), np.cov(xs.T)))
    return out


# 100 steps: near exact. 10 steps (the default): Euler's discretisation error pulls the means
# ~0.1 toward the origin and the component weights by ~0.02 on this target, still far below its spread.
@pytest.mark.parametrize("steps,tol_mean,tol_cov,tol_w", [(100, 0.03, 0.025, 0.02), (10, 0.12, 0.05, 0.03)])
def test_euler_sampler_recovers_gaussian_mixture(sampler, steps, tol_mean, tol_cov, tol_w):
    noise = jax.random.normal(jax.random.key(0), (4000, 2))
    x = np.asarray(sampler(noise, steps), np.float64)
    # Assign samples to the nearer mixture mean (the components are well separated).
    comp_of = np.argmin(((x[:, None, :] - MEANS[None]) ** 2).sum(-1), axis=1)
    for k, (w, mu, cov) in enumerate(_moments(x, comp_of)):
        assert w == pytest.approx(WEIGHTS[k], abs=tol_w)
        np.testing.assert_allclose(mu, MEANS[k], atol=tol_mean)
        np.testing.assert_allclose(cov, COVS[k], atol=tol_cov)


def test_euler_sampler_is_exact_for_constant_velocity():
    z = jnp.array([[0.5, -2.0]])
    out = flow.euler_sample(lambda x, t: jnp.full_like(x, 3.0) * (1 + 0 * t), z, 7)
    np.testing.assert_allclose(np.asarray(out), np.asarray(z) - 3.0, rtol=1e-6)


def test_time_distribution_is_shifted_beta():
    t = np.asarray(flow.sample_time(jax.random.key(0), (20000,)))
    assert t.min() >= 0.001 and t.max() <= 1.0
    s = (t - 0.001) / 0.999  # Beta(1.5, 1): CDF s^1.5, mean 0.6
    assert s.mean() == pytest.approx(0.6, abs=0.01)
    for q in (0.2, 0.5, 0.8):
        assert np.mean(s <= q) == pytest.approx(q ** 1.5, abs=0.015)


def test_interpolation_endpoints_and_velocity():
    a, n = jnp.array([1.0, -2.0]), jnp.array([0.3, 0.4])
    np.testing.assert_allclose(flow.interpolate(a, n, 1.0)[0], n)
    np.testing.assert_allclose(flow.interpolate(a, n, 0.0)[0], a)
    h = 1e-3
    fd = (flow.interpolate(a, n, 0.5 + h)[0] - flow.interpolate(a, n, 0.5 - h)[0]) / (2 * h)
    np.testing.assert_allclose(fd, flow.interpolate(a, n, 0.5)[1], rtol=1e-3)


def test_loss_weight_masks_padding_and_invalid_steps():
    w = np.asarray(flow.loss_weight(3, 14, 16, jnp.array([True, False, True])))
    assert w.shape == (3, 16) and w[:, 14:].sum() == 0 and w[1].sum() == 0 and w[0, :14].sum() == 14
    per_entry = jnp.ones((3, 14)).at[0, 7:].set(0)  # e.g. the right arm's targets unknown at step 0
    assert np.asarray(flow.loss_weight(3, 14, 16, per_entry))[0].sum() == 7
    with pytest.raises(ValueError, match="action_pad_dim"):
        flow.pad_actions(jnp.zeros((3, 20)), 16)
    pred, target = jnp.ones((3, 16)), jnp.zeros((3, 16))
    assert float(flow.masked_mse(pred.at[1].set(9.0), target, w)) == pytest.approx(1.0)
