"""Input checks shared by the policies subpackage.

Every public function of :mod:`hgrasp_torch.policies` accepts torch tensors or numpy arrays
(or nested sequences) and converts them with :func:`as_float64`, which always *copies*: a
caller's array is never aliased, so nothing done here can mutate it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError

__all__ = ["as_float64", "check_positive", "check_fraction", "variance_vector"]


def _describe(x: Any) -> str:
    if isinstance(x, Tensor):
        return f"a torch tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    if isinstance(x, np.ndarray):
        return f"a numpy array of shape {x.shape} and dtype {x.dtype}"
    return f"a {type(x).__name__}"


def as_float64(
    x: Any,
    name: str,
    *,
    ndim: int,
    shape: Sequence[int | None] | None = None,
    hint: str = "",
    allow_empty: bool = False,
) -> Tensor:
    """Copies ``x`` into a new CPU float64 tensor after checking its rank, sizes and values.

    Args:
        x: a torch tensor, numpy array, or nested sequence of real numbers.
        name: the argument's name, used in error messages.
        ndim: the required number of dimensions.
        shape: required sizes, ``None`` for "any size"; length ``ndim``.
        hint: how to fix a wrong shape, appended to the message.
        allow_empty: whether a zero-size array is acceptable.

    Returns:
        A float64 tensor of the same values; never shares memory with ``x``.

    Raises:
        InputError: the values are not real numbers.
        ShapeError: wrong rank or sizes.
        NonFiniteError: NaN or infinite entries.
    """
    if isinstance(x, Tensor):
        if x.is_complex() or x.dtype == torch.bool:
            raise InputError(
                f"{name} must hold real numbers; got {_describe(x)}. Pass a float64 tensor."
            )
        t = x.detach().to(device="cpu", dtype=torch.float64, copy=True)
    else:
        try:
            a = np.array(x, dtype=None, copy=True)
        except (TypeError, ValueError) as err:  # ragged sequences and the like
            raise InputError(
                f"{name} must be an array of real numbers; got {_describe(x)} ({err})."
            ) from err
        if a.dtype.kind not in "iuf":
            raise InputError(
                f"{name} must hold real numbers; got {_describe(x)}. "
                "Pass a float64 numpy array or torch tensor."
            )
        t = torch.from_numpy(a.astype(np.float64, copy=True))
    fix = f" {hint}" if hint else ""
    if t.dim() != ndim:
        raise ShapeError(
            f"{name} must have {ndim} dimension(s); got {_describe(x)}.{fix}"
        )
    if shape is not None:
        for axis, (got, want) in enumerate(zip(t.shape, shape, strict=True)):
            if want is not None and got != want:
                raise ShapeError(
                    f"{name} must have size {want} along axis {axis} (expected shape "
                    f"{tuple('any' if s is None else s for s in shape)}); got "
                    f"{_describe(x)}.{fix}"
                )
    if not allow_empty and t.numel() == 0:
        raise ShapeError(f"{name} must not be empty; got {_describe(x)}.{fix}")
    if not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise NonFiniteError(
            f"{name} must be finite; got {bad} NaN or infinite entries in {_describe(x)}. "
            "Drop or repair those rows before calling."
        )
    return t


def check_positive(value: float, name: str, *, strict: bool = True) -> float:
    """Returns ``float(value)`` after checking it is a finite number > 0 (>= 0 if not strict)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a real number; got {value!r}.") from err
    ok = np.isfinite(v) and (v > 0 if strict else v >= 0)
    if not ok:
        rel = "> 0" if strict else ">= 0"
        raise InputError(f"{name} must be finite and {rel}; got {value!r}.")
    return v


def check_fraction(value: float, name: str) -> float:
    """Returns ``float(value)`` after checking ``0 < value <= 1``."""
    v = check_positive(value, name)
    if v > 1.0:
        raise InputError(f"{name} must lie in (0, 1]; got {value!r}.")
    return v


def variance_vector(value: Any, name: str, dim: int) -> Tensor:
    """A non-negative variance floor as a ``dim`` float64 vector (a scalar is broadcast)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = torch.full((dim,), float(value), dtype=torch.float64)
    else:
        v = as_float64(value, name, ndim=1, shape=(dim,),
                       hint=f"Pass a scalar or one variance per theta dimension ({dim}).")
    if not bool(torch.isfinite(v).all()) or bool((v < 0).any()):
        raise InputError(f"{name} must be finite and >= 0; got {v.tolist()}.")
    return v
