"""Tests of the shared input checks of hgrasp_torch.policies."""

import numpy as np
import pytest
import torch

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.policies._validation import (
    as_float64,
    check_fraction,
    check_positive,
    variance_vector,
)


@pytest.mark.parametrize("make", [np.array, torch.tensor, lambda x: x], ids=["np", "torch", "list"])
def test_as_float64_copies_and_converts(make):
    src = make([[1, 2], [3, 4]])
    out = as_float64(src, "x", ndim=2, shape=(2, None))
    assert out.dtype == torch.float64
    out.fill_(0.0)  # never aliases the caller's memory
    np.testing.assert_array_equal(np.asarray(src), [[1, 2], [3, 4]])


def test_as_float64_rejects_bad_values_with_typed_errors():
    with pytest.raises(ShapeError, match="2 dimension"):
        as_float64(np.zeros(3), "x", ndim=2, hint="reshape it")
    with pytest.raises(ShapeError, match="size 4 along axis 1"):
        as_float64(np.zeros((2, 3)), "x", ndim=2, shape=(None, 4))
    with pytest.raises(ShapeError, match="empty"):
        as_float64(np.zeros((0, 3)), "x", ndim=2)
    with pytest.raises(NonFiniteError, match="1 NaN"):
        as_float64(np.array([1.0, np.inf]), "x", ndim=1)
    with pytest.raises(InputError, match="real numbers"):
        as_float64(torch.tensor([1 + 2j]), "x", ndim=1)
    with pytest.raises(InputError, match="real numbers"):
        as_float64([[1.0], [1.0, 2.0]], "x", ndim=2)


def test_scalar_checks():
    assert check_positive(2, "a") == 2.0
    assert check_positive(0.0, "a", strict=False) == 0.0
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(InputError):
            check_positive(bad, "a")
    assert check_fraction(1.0, "b") == 1.0
    with pytest.raises(InputError, match=r"\(0, 1\]"):
        check_fraction(1.01, "b")
    np.testing.assert_array_equal(variance_vector(0.5, "v", 3).numpy(), [0.5] * 3)
    with pytest.raises(InputError, match=">= 0"):
        variance_vector([1.0, -1.0], "v", 2)
    with pytest.raises(ShapeError):
        variance_vector([1.0, 1.0], "v", 3)
