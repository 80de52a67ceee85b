"""A fixed simulated depth camera that returns the object's partial point cloud.

The camera renders depth and a segmentation mask with PyBullet's TinyRenderer (works in
DIRECT mode), keeps the pixels of the requested body, and back-projects them into the world
frame through the inverse of the OpenGL projection-view matrix. Normals are estimated from
the organised depth image (cross product of the neighbouring points' differences) and
oriented towards the camera, i.e. out of the object.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pybullet as p

from hgrasp_torch.exceptions import PointCloudError, SimulationError
from hgrasp_torch.sim.config import CameraConfig

__all__ = ["DepthCamera", "CameraCapture"]


class CameraCapture(NamedTuple):
    """One capture of the object.

    Attributes:
        points: ``n x 3`` world points on the object's camera-facing surface.
        normals: ``n x 3`` unit normals pointing out of the object (towards the camera).
        camera_position: ``3`` camera origin in the world.
        depth: ``H x W`` linear depth image (m; ``far`` where nothing was hit).
        mask: ``H x W`` bool, pixels of the object.
    """

    points: np.ndarray
    normals: np.ndarray
    camera_position: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


class DepthCamera:
    """A depth camera at a fixed viewpoint.

    Args:
        config: intrinsics, pose and noise.

    Example:
        >>> cam = DepthCamera(CameraConfig())
        >>> cap = cam.capture(client_id, body_id, rng)   # doctest: +SKIP
    """

    def __init__(self, config: CameraConfig | None = None) -> None:
        self.config = config or CameraConfig()
        c = self.config
        self._view = p.computeViewMatrix(c.position, c.target, c.up)
        self._proj = p.computeProjectionMatrixFOV(c.fov, c.width / c.height, c.near, c.far)
        view = np.asarray(self._view, dtype=np.float64).reshape(4, 4).T
        proj = np.asarray(self._proj, dtype=np.float64).reshape(4, 4).T
        self._inv_pv = np.linalg.inv(proj @ view)
        u = (np.arange(c.width) + 0.5) / c.width * 2 - 1
        v = 1 - (np.arange(c.height) + 0.5) / c.height * 2
        self._ndc_x, self._ndc_y = np.meshgrid(u, v)

    @property
    def position(self) -> np.ndarray:
        """``3`` camera origin in the world."""
        return np.asarray(self.config.position, dtype=np.float64)

    def _render(self, client_id: int, hidden: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        restore = _hide(client_id, hidden)
        try:
            _, _, _, depth_buf, seg = p.getCameraImage(
                c.width, c.height, self._view, self._proj,
                renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK * 0,
                physicsClientId=client_id,
            )
        except p.error as exc:  # pragma: no cover - a disconnected client
            raise SimulationError(f"camera render failed: {exc}") from exc
        finally:
            _show(client_id, restore)
        depth_buf = np.asarray(depth_buf, dtype=np.float64).reshape(c.height, c.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(c.height, c.width)
        return depth_buf, seg

    def capture(
        self, client_id: int, body_id: int, rng: np.random.Generator | None = None,
        hidden: Sequence[int] = (),
    ) -> CameraCapture:
        """Renders and returns the points of one body.

        Back-projection and normals are computed on the object's bounding box in the image
        (one pixel of margin), which gives the same points as the whole image.

        Args:
            client_id: PyBullet client.
            body_id: the body (object) to segment.
            rng: generator for depth noise (required when ``depth_noise > 0``).
            hidden: bodies left out of the render (made transparent for it and restored):
                they neither appear nor occlude.

        Raises:
            PointCloudError: the body is not visible.
        """
        c = self.config
        depth_buf, seg = self._render(client_id, hidden)
        mask = seg == body_id
        if c.depth_noise > 0:
            if rng is None:
                raise SimulationError("depth noise needs a random generator (rng)")
            lin = c.far * c.near / (c.far - (c.far - c.near) * depth_buf)
            lin = lin + rng.normal(scale=c.depth_noise, size=lin.shape)
            lin = np.clip(lin, c.near, c.far)
            depth_buf = (c.far - c.far * c.near / lin) / (c.far - c.near)
        linear = c.far * c.near / (c.far - (c.far - c.near) * depth_buf)
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        if len(rows) == 0:
            raise _not_visible(body_id, mask, c)
        # the object's bounding box plus the one-pixel ring its normals' differences read
        # (a box cut by the image's edge drops the edge's pixels, as the whole image does)
        y0, y1 = max(rows[0] - 1, 0), min(rows[-1] + 2, c.height)
        x0, x1 = max(cols[0] - 1, 0), min(cols[-1] + 2, c.width)
        box = (slice(y0, y1), slice(x0, x1))
        pts_img = self._unproject(depth_buf[box], box)
        normals_img = self._normals(pts_img, mask[box])
        valid = mask[box] & np.all(np.isfinite(normals_img), axis=-1)
        if valid.sum() < 3:
            raise _not_visible(body_id, mask, c)
        return CameraCapture(
            points=pts_img[valid].copy(),
            normals=normals_img[valid].copy(),
            camera_position=self.position.copy(),
            depth=linear,
            mask=mask,
        )

    def _unproject(self, depth_buf: np.ndarray,
                   box: tuple[slice, slice] = (slice(None), slice(None))) -> np.ndarray:
        """World points of the pixels of ``box`` (``depth_buf`` is that box of the buffer)."""
        ndc = np.stack(
            [self._ndc_x[box], self._ndc_y[box], 2 * depth_buf - 1, np.ones_like(depth_buf)],
            axis=-1,
        )
        w = ndc @ self._inv_pv.T
        return w[..., :3] / w[..., 3:4]

    def _normals(self, pts: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Per-pixel normals from central differences, only where all four neighbours are on
        the object; NaN elsewhere."""
        h, w = mask.shape
        out = np.full((h, w, 3), np.nan)
        m = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
        dx = pts[1:-1, 2:] - pts[1:-1, :-2]
        dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
        n = np.cross(dx, dy)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        ok = m & (norm[..., 0] > 1e-12)
        n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), np.nan)
        # orient towards the camera (out of the object)
        to_cam = self.position - pts[1:-1, 1:-1]
        flip = np.sum(n * to_cam, axis=-1) < 0
        n[flip] *= -1
        # border pixels of the object: borrow the nearest interior normal is not attempted;
        # they are dropped (NaN) so every returned point has a reliable normal.
        out[1:-1, 1:-1] = n
        return out


def _not_visible(body_id: int, mask: np.ndarray, c: CameraConfig) -> PointCloudError:
    return PointCloudError(
        f"the object (body {body_id}) covers {int(mask.sum())} pixels of the "
        f"{c.width}x{c.height} camera image; move the camera or the object into view"
    )


def _hide(client_id: int, bodies: Sequence[int]) -> list[tuple[int, int, int, list[float]]]:
    """Makes every visual shape of ``bodies`` transparent (TinyRenderer then skips it);
    returns what :func:`_show` needs to restore their colours."""
    saved = []
    for b in bodies:
        per_link: dict[int, int] = {}
        for v in p.getVisualShapeData(b, physicsClientId=client_id):
            link = int(v[1])
            k = per_link.get(link, 0)
            per_link[link] = k + 1
            rgba = list(v[7])
            if rgba[3] > 0:
                p.changeVisualShape(b, link, shapeIndex=k, rgbaColor=rgba[:3] + [0.0],
                                    physicsClientId=client_id)
                saved.append((b, link, k, rgba))
    return saved


def _show(client_id: int, saved: Sequence[tuple[int, int, int, list[float]]]) -> None:
    for b, link, k, rgba in saved:
        p.changeVisualShape(b, link, shapeIndex=k, rgbaColor=rgba, physicsClientId=client_id)
