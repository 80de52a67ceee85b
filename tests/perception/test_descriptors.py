"""Cloud shape descriptors appended to the context: closed forms and invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hgrasp_torch.exceptions import InputError
from hgrasp_torch.perception.descriptors import DESCRIPTORS, cloud_descriptors


def _cylinder_surface(radius: float, height: float, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * math.pi, n)
    z = rng.uniform(0, height, n)
    return np.stack([radius * np.cos(a), radius * np.sin(a), z], axis=1)


def _yaw(points: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return points @ r.T + shift


def test_height_and_width_of_a_cylinder_are_its_size():
    pts = _cylinder_surface(0.0125, 0.12, 4000)
    h, w = cloud_descriptors(pts, ["height", "width"])
    # z uniform on [0, H]: the 98th percentile is 0.98 H
    assert h == pytest.approx(0.98 * 0.12, rel=0.01)
    # every point is exactly one radius from the axis; the centroid lies near the axis
    assert w == pytest.approx(2 * 0.0125, rel=0.02)


def test_descriptors_do_not_change_with_the_objects_position_and_yaw():
    pts = _cylinder_surface(0.02, 0.05, 3000, seed=1)
    pts[:, 0] *= 1.8  # an elliptic section, so yaw is not a symmetry of the cloud
    base = cloud_descriptors(pts, ["height", "width"])
    moved = _yaw(pts, 0.9, np.array([0.61, -0.13, 0.0]))
    assert np.allclose(cloud_descriptors(moved, ["height", "width"]), base, atol=1e-12)
    # lifting the object (a pedestal) raises its top by the same amount
    lifted = pts + np.array([0.0, 0.0, 0.04])
    assert cloud_descriptors(lifted, ["height"])[0] == pytest.approx(base[0] + 0.04, abs=1e-12)


def test_order_follows_the_names_and_none_is_empty():
    pts = _cylinder_surface(0.03, 0.1, 500)
    hw = cloud_descriptors(pts, ["height", "width"])
    wh = cloud_descriptors(pts, ["width", "height"])
    assert np.array_equal(hw, wh[::-1])
    assert cloud_descriptors(pts, []).shape == (0,)
    assert set(DESCRIPTORS) >= {"height", "width"}


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((5, 2)),
                                 np.array([[0.0, 0.0, np.nan]])])
def test_bad_clouds_are_typed_errors(bad):
    with pytest.raises(InputError):
        cloud_descriptors(bad, ["height"])


def test_unknown_descriptor_is_named():
    with pytest.raises(InputError, match="volume"):
        cloud_descriptors(np.zeros((3, 3)), ["volume"])
