"""RGB pictures of a PyBullet scene for review (contact sheets), not for perception.

:func:`render_rgb` renders a client's scene with PyBullet's TinyRenderer (which works in
DIRECT mode, with no display) from a camera on a sphere around a target point: ``yaw`` is
the camera's azimuth about the world z axis, measured from +x towards +y, and ``pitch`` its
elevation above the target's horizontal plane (positive: the camera looks down).
:func:`render_grasp` frames a :class:`~hgrasp_torch.sim.GraspSimulator`'s object and hand as
they are now: right after :meth:`~hgrasp_torch.sim.GraspSimulator.execute`, the scene is as
the rollout left it (the object held up in the hand, or the failure as it ended) until the
next ``reset`` or ``execute`` rebuilds it. An object that would show as a few pixels only
(a small one, framed together with a hand that ended far from it) gets a magenta ring
around it, so that it is found at a glance. :func:`project_points` gives the pixel of a
world point in a picture of :func:`render_rgb`.

Example::

    sim = GraspSimulator()
    sim.reset("P1", seed=3)
    res = sim.execute(sim.scripted_theta(GraspType.PRECISION), GraspType.PRECISION)
    image = render_grasp(sim)               # 240 x 320 x 3 uint8
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p

from hgrasp_torch.exceptions import InputError, SimulationError

__all__ = ["render_rgb", "render_grasp", "framing_distance", "project_points", "MARK_COLOR"]

#: Default review view: from the front (+x, the side away from the robot's base), a little
#: to the +y side and above, so the arm comes in from behind the hand.
DEFAULT_YAW = 35.0
DEFAULT_PITCH = 30.0

#: Colour (RGB) of the ring :func:`render_grasp` draws around an object too small to find.
MARK_COLOR = (255, 0, 255)

#: Azimuths :func:`render_grasp` chooses among (degrees), the default view first.
CANDIDATE_YAWS: tuple[float, ...] = (35.0, -35.0, 80.0, -80.0, 125.0, -125.0, 0.0, 180.0)


def render_rgb(client_id: int, target: Sequence[float], distance: float, yaw: float = DEFAULT_YAW,
               pitch: float = DEFAULT_PITCH, width: int = 320, height: int = 240, *,
               fov: float = 40.0, light_direction: Sequence[float] = (0.6, 0.4, 1.0)
               ) -> np.ndarray:
    """Renders the scene of ``client_id`` as an RGB image.

    Args:
        client_id: a connected PyBullet client.
        target: ``3`` world point the camera looks at.
        distance: camera distance from ``target`` (m).
        yaw: camera azimuth about world z (degrees from +x towards +y).
        pitch: camera elevation (degrees, positive = above the target, looking down).
        width: image width (pixels).
        height: image height (pixels).
        fov: vertical field of view (degrees).
        light_direction: ``3`` direction towards the light (world frame).

    Returns:
        ``height x width x 3`` uint8 image.

    Raises:
        InputError: a non-finite target, a distance <= 0, a size < 8 pixels or a field of
            view outside (1, 170) degrees.
        SimulationError: PyBullet could not render (e.g. a disconnected client).
    """
    rgba, _ = _render(client_id, target, distance, yaw, pitch, width, height, fov,
                      light_direction, segmentation=False)
    return rgba[..., :3].copy()


def project_points(points: np.ndarray, target: Sequence[float], distance: float,
                   yaw: float = DEFAULT_YAW, pitch: float = DEFAULT_PITCH, width: int = 320,
                   height: int = 240, *, fov: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of world points in the picture :func:`render_rgb` renders with these camera
    arguments.

    Args:
        points: ``n x 3`` world points.
        target, distance, yaw, pitch, width, height, fov: as :func:`render_rgb`'s.

    Returns:
        ``n x 2`` pixel coordinates ``(column, row)`` (floats; the image spans
        ``[0, width] x [0, height]``, row 0 at the top) and ``n`` booleans: the point is in
        front of the camera.
    """
    tgt = np.asarray(target, dtype=np.float64).reshape(3)
    eye = tgt + distance * _eye_direction(yaw, pitch)
    f = tgt - eye
    f /= np.linalg.norm(f)
    side = np.cross(f, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, f)
    d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - eye
    depth = d @ f
    t = math.tan(math.radians(fov) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (d @ side) / (depth * t * (width / height))
        y = (d @ up) / (depth * t)
    px = np.stack([(x + 1) / 2 * width, (1 - y) / 2 * height], axis=1)
    return px, depth > 0


def framing_distance(radius: float, fov: float = 40.0, aspect: float = 4 / 3,
                     margin: float = 1.1) -> float:
    """The camera distance at which a ball of ``radius`` fills the view (times ``margin``).

    Args:
        radius: the ball's radius (m).
        fov: vertical field of view (degrees).
        aspect: image width / height.
        margin: > 1 leaves space around the ball.
    """
    half = math.radians(fov) / 2
    narrow = math.atan(math.tan(half) * min(1.0, aspect))  # the narrower half-angle
    return float(margin * radius / math.sin(narrow))


def render_grasp(sim: Any, width: int = 320, height: int = 240, *, yaw: float | None = None,
                 pitch: float = DEFAULT_PITCH, fov: float = 40.0, hand_radius: float = 0.1,
                 min_radius: float = 0.1, yaws: Sequence[float] = CANDIDATE_YAWS,
                 keep_default: float = 0.8, mark_below: int = 16) -> np.ndarray:
    """The object and the hand of a simulator as they are now, framed together.

    The camera looks at the middle of the box that holds the object's bounding box and a
    ball of ``hand_radius`` around the hand's tool frame, from a distance at which that box
    fits. With ``yaw=None`` the azimuth is chosen per picture, so that the arm does not
    hide the grasp: each of ``yaws`` is rendered small with a segmentation mask, scored by
    the pixels of the object (counted twice) and of the hand's links (palm and fingers) it
    shows; the first (the default view) is kept when it scores at least ``keep_default``
    times the best, else the best is taken.

    Args:
        sim: a :class:`~hgrasp_torch.sim.GraspSimulator` after ``reset`` (usually right after
            ``execute``).
        width: image width (pixels).
        height: image height (pixels).
        yaw: camera azimuth (degrees, see :func:`render_rgb`); ``None``: chosen as above.
        pitch: camera elevation (degrees).
        fov: vertical field of view (degrees).
        hand_radius: radius (m) of the ball around the tool frame that holds the hand.
        min_radius: the smallest half-diagonal (m) framed, so a small object is not
            magnified beyond recognition.
        yaws: the azimuths tried when ``yaw`` is ``None``, the default view first.
        keep_default: share of the best score at which the first of ``yaws`` is kept.
        mark_below: an object whose bounding box spans fewer pixels than this (its wider
            side in the picture) gets a ring of :data:`MARK_COLOR` around it; 0: never.

    Returns:
        ``height x width x 3`` uint8 image.

    Raises:
        InputError: ``sim`` has no PyBullet scene with an object (call ``reset`` first), or
            a bad image size.
        SimulationError: PyBullet could not render.
    """
    scene = getattr(sim, "scene", None)
    if scene is None or getattr(scene, "obj", None) is None:
        raise InputError("render_grasp needs a simulator with a placed object (reset first)")
    c = scene.client
    desc = sim.model.description
    try:
        lo, hi = (np.asarray(v, dtype=np.float64) for v in p.getAABB(
            scene.obj.body, physicsClientId=c))
        obj_box = (lo.copy(), hi.copy())
        palm = _tool_position(scene, desc.tool)
    except p.error as exc:
        raise SimulationError(f"render_grasp: cannot read the scene: {exc}") from exc
    if palm is not None and np.all(np.isfinite(palm)):
        lo = np.minimum(lo, palm - hand_radius)
        hi = np.maximum(hi, palm + hand_radius)
    target = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, float(min_radius))
    distance = framing_distance(radius, fov, width / height)
    if yaw is None:
        hand_links = {scene.link_index[n] for n in (*desc.palm_links, *(
            ln for f in desc.fingers.values() for ln in f.links)) if n in scene.link_index}
        yaw = _best_yaw(c, target, distance, pitch, fov, width / height, scene.obj.body,
                        scene.robot, hand_links, yaws, keep_default)
    image = render_rgb(c, target, distance, yaw, pitch, width, height, fov=fov)
    if mark_below > 0:
        olo, ohi = obj_box
        corners = np.array([[x, y, z] for x in (olo[0], ohi[0]) for y in (olo[1], ohi[1])
                            for z in (olo[2], ohi[2])])
        px, front = project_points(corners, target, distance, yaw, pitch, width, height,
                                   fov=fov)
        if front.all():
            span = px.max(axis=0) - px.min(axis=0)
            if span.max() < mark_below:
                centre = (px.max(axis=0) + px.min(axis=0)) / 2
                _ring(image, centre, float(span.max()) / 2 + 6.0, MARK_COLOR)
    return image


# ---------------------------------------------------------------------------- internals


def _render(client_id: int, target: Sequence[float], distance: float, yaw: float,
            pitch: float, width: int, height: int, fov: float,
            light_direction: Sequence[float], *, segmentation: bool
            ) -> tuple[np.ndarray, np.ndarray]:
    """RGBA (``h x w x 4``) and, with ``segmentation``, the mask (``h x w``, -1 for none
    and without it)."""
    tgt = np.asarray(target, dtype=np.float64).reshape(-1)
    if tgt.shape != (3,) or not np.all(np.isfinite(tgt)):
        raise InputError(f"render target: expected 3 finite numbers, got {target!r}")
    if not (math.isfinite(distance) and distance > 0):
        raise InputError(f"render distance: expected a number > 0, got {distance!r}")
    if not (int(width) >= 8 and int(height) >= 8):
        raise InputError(f"render size: expected at least 8 x 8 pixels, got {width} x {height}")
    if not 1.0 < fov < 170.0:
        raise InputError(f"render fov: expected degrees in (1, 170), got {fov!r}")
    w, h = int(width), int(height)
    eye = tgt + distance * _eye_direction(yaw, pitch)
    view = p.computeViewMatrix(eye.tolist(), tgt.tolist(), [0.0, 0.0, 1.0])
    proj = p.computeProjectionMatrixFOV(fov, w / h, 0.01, distance + 5.0)
    flags = (p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation
             else p.ER_NO_SEGMENTATION_MASK)
    try:
        _, _, rgba, _, seg = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, flags=flags,
            lightDirection=[float(v) for v in light_direction], shadow=int(not segmentation),
            physicsClientId=int(client_id))
    except p.error as exc:
        raise SimulationError(f"render failed on PyBullet client {client_id}: {exc}") from exc
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
    if not segmentation:
        return rgba, np.full((h, w), -1, dtype=np.int64)
    return rgba, np.asarray(seg, dtype=np.int64).reshape(h, w)


def _eye_direction(yaw: float, pitch: float) -> np.ndarray:
    """Unit vector from the target towards the camera."""
    a, e = math.radians(yaw), math.radians(pitch)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _ring(image: np.ndarray, centre: np.ndarray, radius: float,
          color: Sequence[int], width: float = 2.0) -> None:
    """Draws a ring (``width`` pixels thick) into ``image`` (``h x w x 3``) in place."""
    h, w = image.shape[:2]
    rows, cols = np.mgrid[0:h, 0:w]
    r = np.hypot(cols + 0.5 - centre[0], rows + 0.5 - centre[1])
    image[np.abs(r - radius) <= width / 2] = np.asarray(color, dtype=image.dtype)


def _tool_position(scene: Any, tool: Any) -> np.ndarray | None:
    """World position of the robot's tool frame origin, or ``None`` without its link."""
    link = scene.link_index.get(tool.link)
    if link is None:
        return None
    st = p.getLinkState(scene.robot, link, computeForwardKinematics=1,
                        physicsClientId=scene.client)
    rot = np.asarray(p.getMatrixFromQuaternion(st[5]), dtype=np.float64).reshape(3, 3)
    return np.asarray(st[4], dtype=np.float64) + rot @ np.asarray(tool.position, float)


def _best_yaw(client_id: int, target: np.ndarray, distance: float, pitch: float, fov: float,
              aspect: float, body: int, robot: int, hand_links: set[int],
              yaws: Sequence[float], keep_default: float) -> float:
    """The azimuth among ``yaws`` that shows most of the object and the hand."""
    if not yaws:
        return DEFAULT_YAW
    h = 60
    w = max(8, round(h * aspect))
    scores = []
    for y in yaws:
        _, seg = _render(client_id, target, distance, y, pitch, w, h, fov, (0, 0, 1),
                         segmentation=True)
        ids = seg & ((1 << 24) - 1)
        links = (seg >> 24) - 1
        obj = int(np.count_nonzero((seg >= 0) & (ids == body)))
        hand = int(np.count_nonzero((seg >= 0) & (ids == robot)
                                    & np.isin(links, sorted(hand_links))))
        scores.append(2.0 * obj + hand)  # the object counts double: it is what was grasped
    best = int(np.argmax(scores))
    if scores[0] >= keep_default * scores[best]:
        return float(yaws[0])
    return float(yaws[best])
