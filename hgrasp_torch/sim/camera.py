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
        depth: ``H x W`` linear depth image (m; ``far`` where nothing was hit, and outside
            the object's window when the camera renders only that).
        mask: ``H x W`` bool, pixels of the object.
        rgb: ``H x W x 3`` uint8 colour image of the same render (black outside the
            window).
        window: ``(row0, row1, col0, col1)`` the rendered pixels.
    """

    points: np.ndarray
    normals: np.ndarray
    camera_position: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    rgb: np.ndarray | None = None
    window: tuple[int, int, int, int] | None = None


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
        self._proj_m = proj
        self._pv = proj @ view
        self._inv_pv = np.linalg.inv(self._pv)
        u = (np.arange(c.width) + 0.5) / c.width * 2 - 1
        v = 1 - (np.arange(c.height) + 0.5) / c.height * 2
        self._ndc_x, self._ndc_y = np.meshgrid(u, v)

    @property
    def position(self) -> np.ndarray:
        """``3`` camera origin in the world."""
        return np.asarray(self.config.position, dtype=np.float64)

    def _render(self, client_id: int, hidden: Sequence[int] = (),
                window: tuple[int, int, int, int] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth buffer, segmentation and colour of the whole image, or of the pixel
        ``window`` ``(row0, row1, col0, col1)`` alone (an off-axis projection onto the same
        pixel grid; outside it the buffers read far, -1 and black)."""
        c = self.config
        w, h, proj = c.width, c.height, self._proj
        if window is not None:
            y0, y1, x0, x1 = window
            w, h = x1 - x0, y1 - y0
            # clip-space scale and shift that maps the window's NDC range onto [-1, 1]
            m = np.eye(4)
            m[0, 0], m[0, 3] = c.width / w, -((x0 + x1) / c.width - 1) * c.width / w
            m[1, 1], m[1, 3] = c.height / h, -(1 - (y0 + y1) / c.height) * c.height / h
            proj = (m @ self._proj_m).T.reshape(-1).tolist()
        restore = _hide(client_id, hidden)
        try:
            _, _, rgba, depth_buf, seg = p.getCameraImage(
                w, h, self._view, proj,
                renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK * 0,
                physicsClientId=client_id,
            )
        except p.error as exc:  # pragma: no cover - a disconnected client
            raise SimulationError(f"camera render failed: {exc}") from exc
        finally:
            _show(client_id, restore)
        depth_buf = np.asarray(depth_buf, dtype=np.float64).reshape(h, w)
        seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3]
        if window is None:
            return depth_buf, seg, rgb
        full_d = np.ones((c.height, c.width))
        full_s = np.full((c.height, c.width), -1, dtype=np.int64)
        full_c = np.zeros((c.height, c.width, 3), dtype=np.uint8)
        full_d[y0:y1, x0:x1], full_s[y0:y1, x0:x1], full_c[y0:y1, x0:x1] = depth_buf, seg, rgb
        return full_d, full_s, full_c

    def object_window(self, client_id: int, body_id: int, margin: int = 2,
                      bounds: tuple[np.ndarray, np.ndarray] | None = None
                      ) -> tuple[int, int, int, int] | None:
        """The pixel window ``(row0, row1, col0, col1)`` that holds the body's bounding box
        (PyBullet's, or ``bounds`` ``(lo, hi)`` when given: a soft body's nodes') as the
        camera sees it (``margin`` pixels around it), or ``None`` when the box is not wholly
        in front of the camera."""
        c = self.config
        if bounds is None:
            bounds = p.getAABB(body_id, physicsClientId=client_id)
        lo, hi = (np.asarray(v, dtype=np.float64) for v in bounds)
        corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        clip = corners @ self._pv.T
        if not np.all(clip[:, 3] > 1e-9):
            return None
        ndc = clip[:, :2] / clip[:, 3:4]
        col = (ndc[:, 0] + 1) / 2 * c.width
        row = (1 - ndc[:, 1]) / 2 * c.height
        x0 = int(max(0, np.floor(col.min()) - margin))
        x1 = int(min(c.width, np.ceil(col.max()) + margin))
        y0 = int(max(0, np.floor(row.min()) - margin))
        y1 = int(min(c.height, np.ceil(row.max()) + margin))
        if x1 - x0 < 3 or y1 - y0 < 3:
            return None
        return y0, y1, x0, x1

    def capture(
        self, client_id: int, body_id: int, rng: np.random.Generator | None = None,
        hidden: Sequence[int] = (),
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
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
            bounds: the body's axis-aligned box ``(lo, hi)`` for the rendered window, when
                PyBullet's is not the body's own (a soft body's: its nodes'; PyBullet's box
                of a soft body holds its collision margin).

        Raises:
            PointCloudError: the body is not visible.
        """
        c = self.config
        window = (self.object_window(client_id, body_id, bounds=bounds) if c.crop_to_object
                  else None)
        depth_buf, seg, rgb = self._render(client_id, hidden, window)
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
            rgb=rgb,
            window=window if window is not None else (0, c.height, 0, c.width),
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
