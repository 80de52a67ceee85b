"""Which backend runs ICP and Algorithm 1's kernels, and the arrays the compiled one takes.

``backend="torch"`` runs the torch core (any device); ``"numba"`` the compiled CPU kernels of
:mod:`hgrasp_torch.perception._icp_numba`; ``"auto"`` (the default) the compiled kernels on a
CPU when Numba loads, else the torch core with one warning. :func:`index_arrays` holds a
:class:`~hgrasp_torch.perception.icp_index.TargetIndex` as the float64 / int64 NumPy arrays the
kernels read (cached per index).
"""

from __future__ import annotations

import warnings
import weakref
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError

if TYPE_CHECKING:
    from hgrasp_torch.perception.icp_index import TargetIndex

__all__ = ["BACKENDS", "numba_kernels", "use_numba", "as_f64", "as_i64", "index_arrays",
           "numba_loop"]

BACKENDS = ("auto", "torch", "numba")
_NUMBA: list[Any] = []  # the kernels module once imported (or an ImportError)
_WARNED: list[bool] = []  # the fallback's warning was given
_INDEX_ARRAYS: weakref.WeakKeyDictionary[TargetIndex, dict[str, Any]] = (
    weakref.WeakKeyDictionary()
)


def numba_kernels() -> Any:
    """The compiled kernels (imported once; Numba compiles them on first use).

    Raises ImportError when Numba is missing or cannot load them (e.g. no writable cache
    directory: set ``NUMBA_CACHE_DIR``); ``backend="auto"`` then falls back to the torch
    core, with one warning."""
    if not _NUMBA:
        try:
            from hgrasp_torch.perception import _icp_numba
        except Exception as exc:  # numba missing, or broken / its cache not writable
            err = exc if isinstance(exc, ImportError) else ImportError(
                f"{type(exc).__name__}: {exc}")
            _NUMBA.append(err)
        else:
            _NUMBA.append(_icp_numba)
    if isinstance(_NUMBA[0], ImportError):
        raise _NUMBA[0]
    return _NUMBA[0]


def use_numba(backend: str, device: torch.device) -> bool:
    """Whether an ICP on ``device`` runs the compiled kernels (``backend``, validated)."""
    if backend not in BACKENDS:
        raise InputError(f"icp: expected backend in {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return False
    if device.type != "cpu":
        if backend == "numba":
            raise InputError(
                f"icp: the numba backend runs on the CPU only, got data on {device}; use "
                f"backend='torch' (or 'auto')"
            )
        return False
    if backend == "numba":
        try:
            numba_kernels()
        except ImportError as exc:
            raise InputError(
                f"icp: backend='numba' needs numba ({exc}); pip install numba, or use "
                f"backend='torch'"
            ) from exc
        return True
    try:  # auto
        numba_kernels()
    except ImportError as exc:
        if not _WARNED:
            _WARNED.append(True)
            warnings.warn(f"icp: the compiled kernels are unavailable ({exc}); using the "
                          f"torch core (slower on a CPU)", RuntimeWarning, stacklevel=3)
        return False
    return True


def as_f64(t: Tensor) -> np.ndarray:
    """A contiguous float64 NumPy array of a CPU tensor, as the kernels take them."""
    return t.detach().to(torch.float64).contiguous().numpy()


def as_i64(t: Tensor) -> np.ndarray:
    """A contiguous int64 NumPy array of a CPU tensor."""
    return t.detach().to(torch.long).contiguous().numpy()


def index_arrays(index: TargetIndex) -> dict[str, Any]:
    """The index as float64 / int64 NumPy arrays for the kernels (cached per index)."""
    got = _INDEX_ARRAYS.get(index)
    if got is None:
        f64, i64 = as_f64, as_i64
        got = {
            "flat": f64(index.flat),
            "normals": (f64(index.normals) if index.normals is not None
                        else np.zeros((1, 3))),
            "nbr": i64(index.neighbors),
            "k_near": int(index.neighbors_near.shape[1]),
            "inv_sep": (f64(index.inv_sep) if index.inv_sep is not None
                        else np.zeros(tuple(index.neighbors.shape))),
            "local_table": i64(index.local_table),
            "local_inv_cell": f64(index.local_inv_cell),
            "coarse_lo": f64(index.coarse_lo),
            "coarse_inv": f64(index.coarse_inv_cell),
            "coarse_table": i64(index.coarse_table),
            "spacing": f64(index.spacing),
            "centroid": f64(index.centroid),
        }
        _INDEX_ARRAYS[index] = got
    return got


def numba_loop(
    index: TargetIndex, xc: Tensor, xl: Tensor, tid: Tensor, r0: Tensor, ti0: Tensor,
    caps: Tensor, max_iterations: int, tolerance: float, gate2: float, accel: float,
    plane: bool, near: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The iterations by the compiled kernel (float64, CPU)."""
    kern = numba_kernels()
    a = index_arrays(index)
    b = xc.shape[0]
    out_r = np.empty((b, 3, 3))
    out_t = np.empty((b, 3))
    out_rmse = np.empty(b)
    out_fit = np.empty(b)
    out_conv = np.zeros(b, dtype=np.bool_)
    out_it = np.zeros(b, dtype=np.int64)
    kern.icp_kernel(
        as_f64(xc), as_i64(xl), as_i64(tid), as_f64(r0), as_f64(ti0), as_i64(caps),
        a["flat"], a["normals"], a["nbr"], a["k_near"], a["inv_sep"], a["local_table"],
        a["local_inv_cell"], a["coarse_lo"], a["coarse_inv"], a["coarse_table"],
        a["spacing"], max_iterations, tolerance, gate2, accel, plane, near,
        out_r, out_t, out_rmse, out_fit, out_conv, out_it,
    )
    t = torch.from_numpy
    return t(out_r), t(out_t), t(out_rmse), t(out_fit), t(out_conv), t(out_it)
