"""Geometry shared by the core packages (no heavy imports: torch only).

Quaternions are (w, x, y, z), as everywhere in hgrasp_torch. ``kinematics`` and
``perception`` both build on this module, so neither has to import the other.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["quat_multiply"]


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of ``... x 4`` quaternions (rotation b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )
