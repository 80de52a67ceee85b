"""Which backend runs ICP and Algorithm 1's kernels, and the arrays the compiled one takes.

``backend="torch"`` runs the torch core (any device); ``"numba"`` the compiled CPU kernels of
:mod:`hgrasp_torch.perception._icp_numba`; ``"auto"`` (the default) the compiled kernels on a
CPU when Numba loads, else the torch core with one warning. :func:`index_arrays` holds a
:class:`~hgrasp_torch.perception.icp_index.TargetIndex` as the float64 / int64 NumPy arrays the
kernels read (cached per index). :func:`pair_index` builds the lighter index the compiled
kernel uses for targets that serve one or a few pairs each (:class:`PairIndex`).
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError
from hgrasp_torch.perception.cloud import pad_clouds
from hgrasp_torch.perception.icp_index import IndexedTargets

if TYPE_CHECKING:
    from hgrasp_torch.perception.icp_index import TargetIndex

__all__ = ["BACKENDS", "PairIndex", "numba_kernels", "use_numba", "as_f64", "as_i64",
           "index_arrays", "numba_loop", "pair_index", "PAIRS_PER_TARGET"]

#: raw targets serving at most this many pairs each get a :class:`PairIndex` on the
#: compiled backend (``benchmarks/bench_icp.py --independent``: building the full index's
#: grids costs about 20 ms a 300-point target, more than its pairs save)
PAIRS_PER_TARGET = 4
_K = 16  # graph neighbours (icp_index's _K_GRAPH)
_K_NEAR = 8  # the "fast" matching's (icp_index's _K_NEAR)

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


@dataclass(frozen=True, eq=False)
class PairIndex(IndexedTargets):
    """The compiled kernel's index of targets that serve one or a few pairs each.

    Only the parts of a :class:`~hgrasp_torch.perception.icp_index.TargetIndex` that pay
    for themselves on such targets: each target's centred points, its 16-nearest-neighbour
    graph with the bisector-plane terms and its point spacing, and in place of the lookup
    and coarse grids one uniform grid, which finds the graph exactly at build time and the
    first matches exactly (``_icp_numba.pair_index_kernel``; about 0.5 ms a 300-point
    target, against about 20 ms for the full index). The kernel follows the matches by
    greedy descent on the graph (``_icp_numba.icp_kernel``). Point-to-point only (no
    normals); CPU, float64.
    """

    points: Tensor
    lengths: Tensor
    centroid: Tensor
    flat: Tensor
    spacing: Tensor
    arrays: dict[str, Any]

    normals = None


def pair_index(target: Tensor | Sequence[Any],
               target_lengths: Tensor | Sequence[int] | None = None) -> PairIndex:
    """A :class:`PairIndex` of ``T`` targets (padded ``T x m x 3`` with ``target_lengths``,
    or a sequence of ``m_t x 3`` clouds; at least 3 points each), for the compiled kernel."""
    pts, lens = pad_clouds(target, target_lengths, name="target", min_points=3)
    if pts.device.type != "cpu":
        raise InputError(f"icp: a PairIndex is built on the CPU, got data on {pts.device}")
    kern = numba_kernels()
    p64 = as_f64(pts)
    t_count, m, _ = p64.shape
    k = min(_K, m - 1)
    lens64 = as_i64(lens)
    # about two points a cell were the cloud a solid; a surface leaves most cells empty
    gdim = np.clip(np.rint(np.cbrt(lens64 / 2.0)), 1, 32).astype(np.int64)
    goff = np.concatenate([[0], np.cumsum(gdim**3 + 1)[:-1]]).astype(np.int64)
    arrays: dict[str, Any] = {
        "flat": np.empty((t_count * m, 3)), "nbr": np.empty((t_count * m, 1 + k), np.int64),
        "k_near": 1 + min(_K_NEAR, k), "inv_sep": np.empty((t_count * m, 1 + k)),
        "spacing": np.empty(t_count), "centroid": np.empty((t_count, 3)),
        "goff": goff, "gdim": gdim, "order": np.empty(t_count * m, np.int64),
        "gstart": np.empty(int((gdim**3 + 1).sum()), np.int64), "glo": np.empty((t_count, 3)),
        "gh": np.empty(t_count),
    }
    kern.pair_index_kernel(
        p64, lens64, k, goff, gdim, arrays["flat"], arrays["nbr"], arrays["inv_sep"],
        arrays["spacing"], arrays["centroid"], arrays["order"], arrays["gstart"],
        arrays["glo"], arrays["gh"],
    )
    flat, spacing, centroid = arrays["flat"], arrays["spacing"], arrays["centroid"]
    t = torch.from_numpy
    return PairIndex(points=pts, lengths=lens, centroid=t(centroid), flat=t(flat),
                     spacing=t(spacing), arrays=arrays)


# what a PairIndex lacks, as the (never read) placeholders the kernel's signature needs
_NO_GRIDS: dict[str, Any] = {
    "normals": np.zeros((1, 3)), "local_table": np.zeros((1, 2), dtype=np.int64),
    "local_inv_cell": np.zeros(1), "coarse_lo": np.zeros((1, 3)), "coarse_inv": np.zeros((1, 3)),
    "coarse_table": np.zeros(1, dtype=np.int64),
}
_NO_PAIR_GRID: dict[str, Any] = {
    "goff": np.zeros(1, dtype=np.int64), "gdim": np.ones(1, dtype=np.int64),
    "order": np.zeros(1, dtype=np.int64), "gstart": np.zeros(2, dtype=np.int64),
    "glo": np.zeros((1, 3)), "gh": np.ones(1),
}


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
    index: TargetIndex | PairIndex, xc: Tensor, xl: Tensor, tid: Tensor, r0: Tensor, ti0: Tensor,
    caps: Tensor, max_iterations: int, tolerance: float, gate2: float, accel: float,
    plane: bool, near: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The iterations by the compiled kernel (float64, CPU)."""
    kern = numba_kernels()
    light = isinstance(index, PairIndex)
    if light:
        a = {**_NO_GRIDS, **index.arrays}
    else:
        a = {**index_arrays(index), **_NO_PAIR_GRID}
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
        out_r, out_t, out_rmse, out_fit, out_conv, out_it, light, a["goff"], a["gdim"],
        a["order"], a["gstart"], a["glo"], a["gh"],
    )
    t = torch.from_numpy
    return t(out_r), t(out_t), t(out_rmse), t(out_fit), t(out_conv), t(out_it)
