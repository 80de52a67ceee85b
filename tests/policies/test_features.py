"""Tests of hgrasp_torch.policies.features against independent numpy/scipy computations."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial.distance import pdist

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.policies import (
    SquaredExponentialFeatures,
    bandwidth_heuristic,
    features_from_dict,
)


def _numpy_features(s, centres, h, bias):
    """Eq. 22 written out with loops, one feature at a time."""
    n, m = s.shape[0], centres.shape[0]
    out = np.empty((n, m + int(bias)))
    for i in range(n):
        col = 0
        if bias:
            out[i, 0] = 1.0
            col = 1
        for j in range(m):
            diff = centres[j] - s[i]
            out[i, col + j] = np.exp(-0.5 * diff @ np.diag(1.0 / h**2) @ diff)
    return out


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("ds", [1, 3, 7])
def test_features_match_eq22_written_out(bias, ds):
    rng = np.random.default_rng(ds)
    s = rng.normal(size=(15, ds))
    centres = rng.normal(size=(6, ds))
    h = rng.uniform(0.3, 2.0, size=ds)
    phi = SquaredExponentialFeatures(centres, h, bias)
    got = phi(s)
    assert got.dtype == torch.float64
    assert got.shape == (15, 6 + int(bias)) and phi.dim == 6 + int(bias)
    np.testing.assert_allclose(got.numpy(), _numpy_features(s, centres, h, bias),
                               rtol=1e-12, atol=1e-300)


def test_feature_at_its_centre_is_one_and_decays_with_distance():
    c = np.array([[0.0, 0.0]])
    phi = SquaredExponentialFeatures(c, np.array([1.0, 2.0]), bias=False)
    vals = phi(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 0.0]])).numpy()[:, 0]
    np.testing.assert_allclose(vals[:3], [1.0, np.exp(-0.5), np.exp(-0.5)], rtol=1e-14)
    assert vals[3] < vals[1]


def test_centres_are_distinct_rows_of_the_data_and_capped_by_n():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(20, 3))
    phi = SquaredExponentialFeatures.from_data(s, 8, generator=torch.Generator().manual_seed(1))
    c = phi.centres.numpy()
    assert c.shape == (8, 3)
    rows = {tuple(r) for r in s}
    assert all(tuple(r) in rows for r in c)
    assert len({tuple(r) for r in c}) == 8
    many = SquaredExponentialFeatures.from_data(s, 50)
    assert many.num_centres == 20 and many.dim == 21


def test_zero_centres_with_bias_is_the_constant_feature():
    phi = SquaredExponentialFeatures.from_data(np.random.default_rng(0).normal(size=(5, 2)), 0)
    np.testing.assert_array_equal(phi(np.ones((4, 2))).numpy(), np.ones((4, 1)))


def test_constant_context_gives_unit_bandwidth_and_all_ones_features():
    s = np.zeros((30, 1))
    phi = SquaredExponentialFeatures.from_data(s, 5)
    np.testing.assert_array_equal(phi.bandwidths.numpy(), [1.0])
    np.testing.assert_array_equal(phi(s).numpy(), np.ones((30, 6)))


def test_median_rule_matches_scipy_pdist_on_standardised_contexts():
    rng = np.random.default_rng(3)
    s = rng.normal(size=(60, 4)) * np.array([0.01, 1.0, 5.0, 100.0]) + 7.0
    s[:, 2] = 3.0  # a constant dimension
    std = s.std(axis=0)
    varying = std > 0
    m = np.median(pdist(s[:, varying] / std[varying]))
    expect = np.ones(4)
    expect[varying] = std[varying] * m
    np.testing.assert_allclose(bandwidth_heuristic(s, "median").numpy(), expect, rtol=1e-10)
    np.testing.assert_allclose(bandwidth_heuristic(s, "median", scale=2.0).numpy(),
                               2.0 * expect, rtol=1e-10)
    std_expect = np.where(varying, std, 1.0)
    np.testing.assert_allclose(bandwidth_heuristic(s, "std").numpy(), std_expect, rtol=1e-12)


def test_median_rule_keeps_features_informative_in_30d_contexts():
    # eq. 9 contexts are 30-D; per-dimension std bandwidths make every off-centre feature
    # exp(-~ds)-small, the median rule keeps them O(1) at the median distance.
    rng = np.random.default_rng(4)
    s = rng.normal(size=(200, 30))
    g = torch.Generator().manual_seed(0)
    med = SquaredExponentialFeatures.from_data(s, 10, bandwidth="median", bias=False,
                                               generator=g)(s).numpy()
    std = SquaredExponentialFeatures.from_data(s, 10, bandwidth="std", bias=False,
                                               generator=torch.Generator().manual_seed(0))(s)
    assert np.median(med) > 0.3
    assert float(std.median()) < 1e-8


def test_explicit_bandwidth_and_refresh():
    rng = np.random.default_rng(5)
    s1, s2 = rng.normal(size=(30, 2)), rng.normal(size=(80, 2)) * 3.0
    fixed = SquaredExponentialFeatures.from_data(s1, 5, bandwidth=[0.5, 0.7])
    again = fixed.refreshed(s2, 12, generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(again.bandwidths.numpy(), [0.5, 0.7])
    assert again.num_centres == 12
    rows = {tuple(r) for r in s2}
    assert all(tuple(r) in rows for r in again.centres.numpy())
    ruled = SquaredExponentialFeatures.from_data(s1, 5)
    fresh = ruled.refreshed(s2)
    np.testing.assert_allclose(fresh.bandwidths.numpy(),
                               bandwidth_heuristic(s2, "median").numpy(), rtol=1e-12)
    assert fresh.num_centres == 5


def test_json_round_trip_is_exact():
    rng = np.random.default_rng(6)
    s = rng.normal(size=(25, 3))
    phi = SquaredExponentialFeatures.from_data(s, 7, bandwidth_scale=1.7)
    back = features_from_dict(json.loads(json.dumps(phi.to_dict())))
    assert back == phi
    torch.testing.assert_close(back(s), phi(s), rtol=0, atol=0)


def test_inputs_are_neither_mutated_nor_aliased():
    rng = np.random.default_rng(7)
    s = rng.normal(size=(10, 2))
    keep = s.copy()
    t = torch.from_numpy(s.copy())
    phi = SquaredExponentialFeatures(s[:3], np.ones(2))
    phi(s)
    phi(t)
    np.testing.assert_array_equal(s, keep)
    before = phi.centres.clone()
    s[:3] = 100.0  # the caller edits its array afterwards
    phi.centres.zero_()  # and the copy handed out
    torch.testing.assert_close(phi.centres, before, rtol=0, atol=0)


def test_bad_inputs_raise_typed_errors():
    phi = SquaredExponentialFeatures(np.zeros((2, 3)), np.ones(3))
    with pytest.raises(ShapeError, match="size 3 along axis 1"):
        phi(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="2 dimension"):
        phi(np.zeros(3))
    with pytest.raises(NonFiniteError):
        phi(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(InputError, match="> 0"):
        SquaredExponentialFeatures(np.zeros((2, 3)), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ShapeError):
        SquaredExponentialFeatures(np.zeros((2, 3)), np.ones(2))
    with pytest.raises(InputError, match="num_centres"):
        SquaredExponentialFeatures.from_data(np.zeros((4, 1)), -1)
    with pytest.raises(InputError, match="bandwidth rule"):
        bandwidth_heuristic(np.zeros((4, 1)), "silverman")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="empty"):
        SquaredExponentialFeatures(np.zeros((0, 2)), np.ones(2), bias=False)
    with pytest.raises(InputError, match="unknown feature type"):
        features_from_dict({"type": "fourier"})
    with pytest.raises(InputError, match="real numbers"):
        phi(np.array([["a", "b", "c"]]))


def test_trend_columns_are_the_centred_scaled_dimensions_between_bias_and_centres():
    rng = np.random.default_rng(3)
    s = rng.normal(size=(20, 4))
    phi = SquaredExponentialFeatures.from_data(s, num_centres=5, linear_dims=[1, 3],
                                               generator=torch.Generator().manual_seed(0))
    out = phi(s).numpy()
    assert phi.dim == 1 + 2 + 5 and phi.trend_dim == 3 and phi.linear_dims == (1, 3)
    lin = (s[:, [1, 3]] - s[:, [1, 3]].mean(0)) / s[:, [1, 3]].std(0)
    np.testing.assert_allclose(out[:, 0], 1.0)
    np.testing.assert_allclose(out[:, 1:3], lin, atol=1e-12)
    se = _numpy_features(s, phi.centres.numpy(), phi.bandwidths.numpy(), bias=False)
    np.testing.assert_allclose(out[:, 3:], se, atol=1e-12)
    # the round trip keeps the trend, and features without one have trend_dim 0
    back = features_from_dict(json.loads(json.dumps(phi.to_dict())))
    assert back == phi and torch.equal(back(s), phi(s))
    plain = SquaredExponentialFeatures.from_data(s, num_centres=5)
    assert plain.trend_dim == 0 and plain.dim == 6
    refreshed = phi.refreshed(s[:10], generator=torch.Generator().manual_seed(1))
    assert refreshed.linear_dims == (1, 3)
    np.testing.assert_allclose(refreshed(s[:10]).numpy()[:, 1:3].mean(0), 0.0, atol=1e-12)


def test_a_constant_trend_dimension_gets_scale_one_and_bad_dims_raise():
    s = np.c_[np.random.default_rng(0).normal(size=(6, 2)), np.full(6, 0.07)]
    phi = SquaredExponentialFeatures.from_data(s, num_centres=2, linear_dims=[2])
    np.testing.assert_allclose(phi(s).numpy()[:, 1], 0.0, atol=1e-15)
    np.testing.assert_allclose(phi(s + np.array([0, 0, 0.5])).numpy()[:, 1], 0.5, atol=1e-12)
    for dims in ([3], [-1], [0, 0]):
        with pytest.raises(InputError):
            SquaredExponentialFeatures(s[:2], np.ones(3), linear_dims=dims)
    with pytest.raises(InputError):
        SquaredExponentialFeatures(s[:2], np.ones(3), linear_dims=[0], linear_scale=[0.0])
