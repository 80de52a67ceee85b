"""Validation helpers: each bad input gets its typed error and a message that says the fix."""

from __future__ import annotations

import pytest
import torch

from hgrasp_torch.exceptions import InputError, NonFiniteError, NotPSDError, ShapeError
from hgrasp_torch.models._checks import (
    as_float_tensor,
    check_covariance,
    check_finite,
    check_last_dim,
)


def test_as_float_tensor():
    assert as_float_tensor([1.0, 2.0], "x").dtype == torch.float32
    assert as_float_tensor(torch.zeros(2, dtype=torch.float64), "x").dtype == torch.float64
    with pytest.raises(InputError, match=r"x\.double\(\)"):
        as_float_tensor(torch.zeros(2, dtype=torch.int64), "x")
    with pytest.raises(InputError, match="cannot convert"):
        as_float_tensor("abc", "x")


def test_check_finite_and_shape():
    check_finite(torch.ones(3), "x")
    with pytest.raises(NonFiniteError, match="1 NaN/inf entry"):
        check_finite(torch.tensor([1.0, float("inf")]), "x")
    check_last_dim(torch.ones(2, 3), 3, "x", min_ndim=2)
    with pytest.raises(ShapeError, match=r"\(\.\.\. x 3\)"):
        check_last_dim(torch.ones(3), 3, "x", min_ndim=2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_check_covariance(dtype):
    a = torch.randn(4, 3, 3, dtype=dtype)
    psd = a @ a.mT
    out = check_covariance(psd, 3, "S")
    assert torch.allclose(out, psd) and out.shape == (4, 3, 3)
    singular = torch.zeros(3, 3, dtype=dtype)
    singular[0, 0] = 1.0
    check_covariance(singular, 3, "S")
    with pytest.raises(NotPSDError, match="smallest eigenvalue"):
        check_covariance(-psd, 3, "S")
    asym = psd.clone()
    asym[0, 0, 1] += 1.0
    with pytest.raises(NotPSDError, match="symmetric"):
        check_covariance(asym, 3, "S")
    with pytest.raises(ShapeError):
        check_covariance(torch.eye(3, dtype=dtype)[:, :2], 3, "S")
