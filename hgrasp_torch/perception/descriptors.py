"""Shape descriptors of the observed cloud, appended to the context s.

The contact features of eq. 9 describe where the fingers touch, not what they touch: a
precision grasp near the table on a short cylinder and on a tall rod has nearly the same
``[x_center, n_center]`` per finger, so a return model over ``[theta, s]`` cannot tell
them apart although the grasp holds one and not the other. The paper leaves the context
open ("our method is not limited to a specific description"); these descriptors add what
the contacts miss, each one number computed from the observed cloud alone, the same for
every candidate of an observation, and unchanged by the object's position and yaw on the
table (the table top is ``z = 0``):

- ``height``: the top of the observed cloud above the table, the 98th percentile of the
  points' ``z`` (robust to a few stray points);
- ``width``: the cloud's horizontal extent, twice the 95th percentile of the points'
  horizontal distance from their horizontal centroid.

Both are lengths in metres, scaled by ``gp.descriptor_scale`` in the return model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from hgrasp_torch.exceptions import InputError

__all__ = ["DESCRIPTORS", "cloud_descriptors"]


def _height(points: np.ndarray) -> float:
    return float(np.percentile(points[:, 2], 98.0))


def _width(points: np.ndarray) -> float:
    xy = points[:, :2]
    r = np.linalg.norm(xy - xy.mean(0), axis=1)
    return float(2.0 * np.percentile(r, 95.0))


#: Descriptor name -> function of an ``n x 3`` world-frame cloud (metres).
DESCRIPTORS: dict[str, Callable[[np.ndarray], float]] = {"height": _height, "width": _width}


def cloud_descriptors(points: object, names: Sequence[str]) -> np.ndarray:
    """The descriptors ``names`` of an observed cloud, in that order.

    Args:
        points: ``n x 3`` world-frame points (the table top at ``z = 0``), ``n >= 1``.
        names: keys of :data:`DESCRIPTORS`.

    Returns:
        ``len(names)`` float64 values.

    Raises:
        InputError: an unknown name, or an empty, malformed or non-finite cloud.
    """
    unknown = [n for n in names if n not in DESCRIPTORS]
    if unknown:
        raise InputError(f"unknown cloud descriptor(s) {unknown}; expected names from "
                         f"{sorted(DESCRIPTORS)}")
    if not names:
        return np.zeros(0)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"cloud descriptors need an n x 3 cloud with n >= 1, got shape "
                         f"{pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError("cloud descriptors need finite points; the cloud holds NaN or inf")
    return np.array([DESCRIPTORS[n](pts) for n in names], dtype=np.float64)
