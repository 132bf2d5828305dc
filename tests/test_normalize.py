"""Streaming normalisation statistics vs numpy, and (un)normalisation."""
from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arms_jax.plumbing.errors import DataError
from train.normalize import (NormStats, StatsAccumulator, compute_stats, normalize, stats_from_json,
                             stats_to_json, unnormalize)


def _batches(data: np.ndarray, sizes):
    out, i = [], 0
    for s in sizes:
        out.append(data[i:i + s])
        i += s
    assert i == len(data)
    return out


def test_exact_while_everything_fits():
    rng = np.random.default_rng(0)
    data = np.concatenate([rng.normal(3, 2, size=(700, 2)), rng.exponential(size=(700, 1))], 1)
    data = data.reshape(-1, 7, 3)   # leading axes are flattened into rows
    acc = StatsAccumulator(3, capacity=1000)
    for b in _batches(data, [1, 17, 40, 2, 40]):
        acc.update(b)
    assert acc.exact and acc.count == 700
    st = acc.finish()
    rows = data.reshape(-1, 3)
    q01, q99 = np.quantile(rows, [0.01, 0.99], axis=0)
    assert np.array_equal(st.q01, q01.astype(np.float32))
    assert np.array_equal(st.q99, q99.astype(np.float32))
    np.testing.assert_allclose(st.mean, rows.mean(0), rtol=1e-6)
    np.testing.assert_allclose(st.std, rows.std(0), rtol=1e-6)


def test_reservoir_quantiles_within_rank_bound_on_a_sorted_stream():
    """A sorted stream: any bias toward early or late rows would shift the quantiles by far more."""
    rng = np.random.default_rng(1)
    n, cap = 200_000, 20_000
    data = np.sort(rng.standard_normal((n, 2)) * [1.0, 5.0] + [0.0, 10.0], axis=0)
    acc = StatsAccumulator(2, capacity=cap, seed=7)
    for b in np.array_split(data, 37):
        acc.update(b)
    assert not acc.exact
    st = acc.finish()
    for q, est in ((0.01, st.q01), (0.99, st.q99)):
        rank = (data < est[None, :]).mean(0)      # empirical CDF of the full data at the estimate
        bound = 4 * math.sqrt(q * (1 - q) / cap)
        assert np.all(np.abs(rank - q) < bound), (q, rank, bound)
    np.testing.assert_allclose(st.mean, data.mean(0), rtol=1e-7, atol=1e-8)   # float32 output
    np.testing.assert_allclose(st.std, data.std(0), rtol=1e-6)


def test_compute_stats_over_dict_batches_and_errors():
    rng = np.random.default_rng(2)
    batches = [{"actions": rng.normal(size=(4, 5, 14)), "state": rng.normal(size=(4, 14)),
                "other": np.zeros(3)} for _ in range(3)]
    stats = compute_stats(batches, ["actions", "state"], capacity=500)
    assert set(stats) == {"actions", "state"} and stats["actions"].q01.shape == (14,)
    ref = np.concatenate([b["actions"].reshape(-1, 14) for b in batches])
    assert np.array_equal(stats["actions"].q99, np.quantile(ref, 0.99, axis=0).astype(np.float32))
    with pytest.raises(DataError, match="expected a feature 'proprio'"):
        compute_stats(batches, ["proprio"])
    with pytest.raises(DataError, match=r"actions: expected an array \[\.\.\., 14\]"):
        StatsAccumulator(14, name="actions").update(np.zeros((3, 7)))
    with pytest.raises(DataError, match="NaN"):
        StatsAccumulator(2).update(np.array([[0.0, np.nan]]))
    with pytest.raises(DataError, match="at least one row"):
        StatsAccumulator(2).finish()


def _stats():
    return NormStats(mean=np.array([0.0, 1.0, 5.0], np.float32), std=np.array([1.0, 2.0, 0.0], np.float32),
                     q01=np.array([-2.0, 0.0, 5.0], np.float32), q99=np.array([2.0, 4.0, 5.0], np.float32))


def test_quantile_maps_q01_q99_to_unit_interval_and_inverts():
    st = _stats()
    x = jnp.asarray([[-2.0, 0.0, 5.0], [2.0, 4.0, 5.0], [0.0, 2.0, 5.0], [6.0, -4.0, 5.0]])
    y = jax.jit(normalize)(x, st)
    np.testing.assert_allclose(y[0, :2], [-1, -1], atol=1e-6)
    np.testing.assert_allclose(y[1, :2], [1, 1], atol=1e-6)
    np.testing.assert_allclose(y[2, :2], [0, 0], atol=1e-6)
    assert np.all(np.isfinite(y)) and np.allclose(y[:, 2], -1)   # constant dim stays finite
    np.testing.assert_allclose(unnormalize(y, st), x, atol=1e-5)
    assert float(jnp.max(jnp.abs(normalize(x, st, clip=True)))) == 1.0
    z = normalize(x, st, mode="zscore")
    np.testing.assert_allclose(z[2, :2], [0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(unnormalize(z, st, mode="zscore"), x, atol=1e-5)


def test_json_round_trip_is_bit_exact():
    rng = np.random.default_rng(3)
    st = {"actions": NormStats(*(rng.normal(size=14).astype(np.float32) for _ in range(4)))}
    back = stats_from_json(json.loads(json.dumps(stats_to_json(st))))
    for f in NormStats._fields:
        assert np.array_equal(getattr(back["actions"], f).view(np.uint32), getattr(st["actions"], f).view(np.uint32))
    with pytest.raises(DataError, match="norm stats 'actions'"):
        stats_from_json({"actions": {"mean": [0.0]}})
