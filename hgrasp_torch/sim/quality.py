"""Analytic grasp quality: the force-closure test and the L1 (Ferrari-Canny) epsilon metric.

Paper eq. 27 rewards a rollout with ``R = c1 * Q + c2 * delta_FC`` where ``Q`` is the L1
grasp quality of Ferrari and Canny (1992) and ``delta_FC`` is 1 when the contacts are in
force closure. Both come from one construction:

1. Each contact ``i`` (position ``p_i``, unit normal ``n_i`` pointing *into* the object)
   gets a linearised Coulomb friction cone of ``m`` edges
   ``f_ij = n_i + mu * (cos(phi_j) t1_i + sin(phi_j) t2_i)``, ``phi_j = 2 pi j / m``,
   where ``t1_i, t2_i`` span the contact's tangent plane. Every edge has a *unit normal
   component* (the L1 convention: the sum of the normal forces is bounded by one).
2. Each edge gives a 6-D wrench ``w_ij = [f_ij, (p_i - c) x f_ij / rho]`` with ``c`` the
   torque reference point (e.g. the object's centre of mass) and ``rho`` the torque scale
   (a length that makes torques commensurate with forces, e.g. the object's radius).
3. ``W`` is the convex hull of all edge wrenches. The grasp is in force closure iff the
   origin lies strictly inside ``W``; ``epsilon`` is the radius of the largest
   origin-centred ball inside ``W`` (the minimum distance from the origin to a facet
   hyperplane), and 0 when the grasp is not in force closure.

Example:
    >>> import numpy as np
    >>> p = np.array([[0.02, 0, 0], [-0.02, 0, 0]])
    >>> n = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    >>> q = grasp_quality(p, n, friction=0.8, center=np.zeros(3), torque_scale=0.02)
    >>> q.force_closure
    False

(Two point contacts cannot resist the torque about the line joining them; see the tests for
three- and four-contact cases that are in force closure.)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError

__all__ = ["GraspQuality", "grasp_quality", "contact_wrenches", "tangent_basis"]

ArrayLike = np.ndarray | torch.Tensor

#: Facets closer to the origin than this (in wrench units) count as "origin on the boundary".
_BOUNDARY_TOL = 1e-9


class GraspQuality(NamedTuple):
    """Result of :func:`grasp_quality`.

    Attributes:
        epsilon: L1 (Ferrari-Canny) epsilon quality, ``>= 0``; 0 when not in force closure.
        force_closure: whether the origin lies strictly inside the convex hull of the
            contact wrenches.
    """

    epsilon: float
    force_closure: bool


def _as_array(x: ArrayLike, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        arr = x.detach().cpu().to(torch.float64).numpy()
    else:
        arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ShapeError(
            f"{name} must have shape k x {' x '.join(map(str, shape_tail))}, got {arr.shape}; "
            "pass one row per contact"
        )
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} holds NaN or infinite values; contacts must be finite")
    return arr


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal, forming a right-handed frame ``(t1, t2, n)``.

    Args:
        normals: ``k x 3`` unit normals.

    Returns:
        ``(t1, t2)``, each ``k x 3``, orthonormal and orthogonal to ``normals``.
    """
    # Cross with the world axis least aligned with each normal: never degenerate.
    axis_idx = np.argmin(np.abs(normals), axis=1)
    helper = np.eye(3)[axis_idx]
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


def contact_wrenches(
    points: ArrayLike,
    normals: ArrayLike,
    friction: float,
    center: ArrayLike,
    torque_scale: float,
    num_cone_edges: int = 8,
) -> np.ndarray:
    """The friction-cone edge wrenches of a set of contacts.

    Args:
        points: ``k x 3`` contact positions.
        normals: ``k x 3`` contact normals pointing into the object (normalised here).
        friction: Coulomb friction coefficient ``mu >= 0``.
        center: ``3`` torque reference point.
        torque_scale: ``rho > 0``; torques are divided by it.
        num_cone_edges: ``m >= 3`` edges per linearised cone.

    Returns:
        ``(k * m) x 6`` wrenches ``[force, torque / rho]``, contact-major.

    Raises:
        ShapeError, NonFiniteError, InputError: on malformed input.
    """
    p = _as_array(points, "points", (3,))
    n = _as_array(normals, "normals", (3,))
    if p.shape[0] != n.shape[0]:
        raise ShapeError(f"points ({p.shape[0]}) and normals ({n.shape[0]}) differ in length")
    c = np.asarray(
        center.detach().cpu().numpy() if isinstance(center, torch.Tensor) else center,
        dtype=np.float64,
    ).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ShapeError(f"center must be a finite 3-vector, got {c!r}")
    if not np.isfinite(friction) or friction < 0:
        raise InputError(f"friction must be finite and >= 0, got {friction}")
    if not np.isfinite(torque_scale) or torque_scale <= 0:
        raise InputError(f"torque_scale must be finite and > 0, got {torque_scale}")
    if int(num_cone_edges) < 3:
        raise InputError(f"num_cone_edges must be >= 3, got {num_cone_edges}")
    m = int(num_cone_edges)
    norms = np.linalg.norm(n, axis=1, keepdims=True)
    if np.any(norms < 1e-12):
        raise InputError("normals must be non-zero vectors")
    n = n / norms
    t1, t2 = tangent_basis(n)
    phi = 2.0 * np.pi * np.arange(m) / m
    # k x m x 3 edge forces with unit normal component.
    f = n[:, None, :] + friction * (
        np.cos(phi)[None, :, None] * t1[:, None, :] + np.sin(phi)[None, :, None] * t2[:, None, :]
    )
    r = (p - c)[:, None, :]
    tau = np.cross(np.broadcast_to(r, f.shape), f) / torque_scale
    return np.concatenate([f, tau], axis=-1).reshape(-1, 6)


def grasp_quality(
    points: ArrayLike,
    normals: ArrayLike,
    friction: float,
    center: ArrayLike,
    torque_scale: float,
    num_cone_edges: int = 8,
) -> GraspQuality:
    """Force closure and the L1 epsilon quality of a set of point contacts with friction.

    Args:
        points: ``k x 3`` contact positions (tensor or array).
        normals: ``k x 3`` contact normals pointing into the object.
        friction: Coulomb friction coefficient ``mu``.
        center: ``3`` torque reference point (object centre).
        torque_scale: length ``rho`` dividing the torques.
        num_cone_edges: edges of each linearised friction cone.

    Returns:
        :class:`GraspQuality`. Contact sets whose wrenches span fewer than 6 dimensions
        (too few contacts, frictionless pairs, collinear contacts) are not in force closure
        (epsilon 0); this never raises for such degenerate but well-formed input.

    Raises:
        ShapeError, NonFiniteError, InputError: on malformed input (wrong shapes, NaN).
    """
    w = contact_wrenches(points, normals, friction, center, torque_scale, num_cone_edges)
    if w.shape[0] < 7:
        return GraspQuality(0.0, False)
    # A hull of lower dimension cannot contain a 6-D ball around the origin.
    sv = np.linalg.svd(w, compute_uv=False)
    if sv.size < 6 or sv[5] <= 1e-9 * max(sv[0], 1e-300):
        return GraspQuality(0.0, False)
    try:
        hull = ConvexHull(w)
    except (QhullError, ValueError):
        return GraspQuality(0.0, False)
    # Facet equations: a . x + b <= 0 inside, |a| = 1; distance of the origin is -b.
    dist = -hull.equations[:, -1]
    eps = float(dist.min())
    if eps <= _BOUNDARY_TOL:
        return GraspQuality(0.0, False)
    return GraspQuality(eps, True)
