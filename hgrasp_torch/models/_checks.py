"""Input validation shared by ``models`` and ``acquisition``.

Every check raises a typed error from :mod:`hgrasp_torch.exceptions` whose message says
what was expected, what came, and how to fix it. None of them uses ``assert``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, NonFiniteError, NotPSDError, ShapeError

__all__ = [
    "as_float_tensor",
    "check_finite",
    "check_last_dim",
    "check_covariance",
]


def as_float_tensor(x: object, name: str) -> Tensor:
    """Returns ``x`` as a floating-point tensor (float32 or float64 kept, others refused).

    Args:
        x: a tensor (or array-like convertible with ``torch.as_tensor``).
        name: the argument's name, for the error message.

    Raises:
        InputError: ``x`` is not numeric, or has an integer, boolean or complex dtype.
    """
    if not isinstance(x, Tensor):
        try:
            x = torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputError(
                f"{name} must be a tensor of real numbers; got {type(x).__name__} that "
                f"torch.as_tensor cannot convert ({exc}). Pass a torch.Tensor."
            ) from exc
    if x.dtype not in (torch.float32, torch.float64):
        raise InputError(
            f"{name} must have dtype float32 or float64; got {x.dtype}. Convert it with "
            f"{name}.double() (GP maths runs in float64)."
        )
    return x


def check_finite(x: Tensor, name: str) -> None:
    """Raises :class:`NonFiniteError` if ``x`` holds NaN or infinite values."""
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise NonFiniteError(
            f"{name} must be finite; got {bad} NaN/inf entr{'y' if bad == 1 else 'ies'} "
            f"in a tensor of shape {tuple(x.shape)}. Remove or impute them before calling."
        )


def check_last_dim(x: Tensor, d: int, name: str, min_ndim: int = 1) -> None:
    """Raises :class:`ShapeError` unless ``x.ndim >= min_ndim`` and ``x.shape[-1] == d``."""
    if x.ndim < min_ndim or x.shape[-1] != d:
        raise ShapeError(
            f"{name} must have shape (... x {d}) with at least {min_ndim} dimension(s); got "
            f"{tuple(x.shape)}. The last dimension is the GP input dimension d = {d}."
        )


def check_covariance(cov: Tensor, d: int, name: str, rtol: float = 1e-8) -> Tensor:
    """Validates a (batch of) covariance matrices and returns its symmetrised version.

    Args:
        cov: ``... x d x d`` covariance(s); singular matrices (zero blocks) are allowed.
        d: the expected matrix size.
        name: the argument's name, for the error message.
        rtol: relative tolerance for asymmetry and for negative eigenvalues (relative to the
            largest absolute entry of each matrix).

    Returns:
        ``(cov + cov^T) / 2`` with the same shape and dtype (differentiable).

    Raises:
        ShapeError: the trailing dimensions are not ``d x d``.
        NonFiniteError: NaN or infinite entries.
        NotPSDError: not symmetric, or an eigenvalue below ``-rtol * max|cov|``.
    """
    if cov.ndim < 2 or cov.shape[-2:] != (d, d):
        raise ShapeError(
            f"{name} must have shape (... x {d} x {d}); got {tuple(cov.shape)}. Pass one "
            f"{d} x {d} covariance shared by all inputs, or one per input."
        )
    check_finite(cov, name)
    with torch.no_grad():
        c = cov.detach().to(torch.float64)
        scale = c.abs().amax(dim=(-2, -1)).clamp_min(torch.finfo(torch.float64).tiny)
        asym = (c - c.transpose(-2, -1)).abs().amax(dim=(-2, -1))
        if bool((asym > rtol * scale + 1e-300).any()):
            worst = float((asym / scale).max())
            raise NotPSDError(
                f"{name} must be symmetric; got a relative asymmetry of {worst:.3g} (tolerance "
                f"{rtol:g}). Symmetrise it with (S + S.mT) / 2."
            )
        eig = torch.linalg.eigvalsh(0.5 * (c + c.transpose(-2, -1)))
        min_eig = eig[..., 0]
        tol = 1e3 * d * torch.finfo(torch.float64).eps * scale + rtol * scale
        if bool((min_eig < -tol).any()):
            worst = float(min_eig.min())
            raise NotPSDError(
                f"{name} must be positive semi-definite; got a smallest eigenvalue of "
                f"{worst:.3g}. Pass a valid covariance (e.g. L @ L.mT), or clip negative "
                f"eigenvalues to zero."
            )
    return 0.5 * (cov + cov.transpose(-2, -1))
