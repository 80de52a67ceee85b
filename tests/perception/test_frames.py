"""Candidate frame: exact inverses and invariance to planar rigid motions of the object."""

from __future__ import annotations

import math

import pytest
import torch

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.perception.frames import CandidateFrame, make_frames, quaternion_multiply

FINGERS2 = ("thumb", "index")


def _contexts(n: int, g: torch.Generator) -> torch.Tensor:
    c = torch.randn(n, 2, 6, generator=g, dtype=torch.float64) * 0.03
    c[..., 2] = c[..., 2].abs() + 0.02  # above the table
    c[..., 3:] = torch.nn.functional.normalize(torch.randn(n, 2, 3, generator=g,
                                                           dtype=torch.float64), dim=-1)
    return c.reshape(n, 12)


def _thetas(n: int, g: torch.Generator) -> torch.Tensor:
    x = torch.randn(n, 6, generator=g, dtype=torch.float64) * 0.1
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=torch.float64), dim=-1)
    return torch.cat([x, q], 1)


def _planar_motion(s: torch.Tensor, theta: torch.Tensor, psi: float, t: torch.Tensor):
    c, si = math.cos(psi), math.sin(psi)
    r = torch.tensor([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    n = s.shape[0]
    s2 = s.reshape(n, 2, 2, 3).clone()
    s2[:, :, 0] = s2[:, :, 0] @ r.T + t
    s2[:, :, 1] = s2[:, :, 1] @ r.T
    th = theta.clone()
    th[:, :3] = theta[:, :3] @ r.T + t
    th[:, 3:6] = theta[:, 3:6] @ r.T + t
    qr = torch.tensor([math.cos(psi / 2), 0, 0, math.sin(psi / 2)], dtype=torch.float64)
    th[:, 6:] = quaternion_multiply(qr.expand(n, 4), theta[:, 6:])
    return s2.reshape(n, 12), th


def test_round_trips_are_exact_inverses():
    g = torch.Generator().manual_seed(0)
    s, theta = _contexts(50, g), _thetas(50, g)
    f = CandidateFrame.from_context(s, FINGERS2)
    assert torch.allclose(f.context_to_world(f.context_to_local(s)), s, atol=1e-12)
    assert torch.allclose(f.context_to_local(f.context_to_world(s)), s, atol=1e-12)
    back = f.theta_to_world(f.theta_to_local(theta))
    assert torch.allclose(back[:, :6], theta[:, :6], atol=1e-12)
    # quaternions: equal up to sign (q and -q are the same rotation); here exactly equal
    assert torch.allclose(back[:, 6:], theta[:, 6:], atol=1e-12)


def test_frame_axes_follow_the_definition():
    s = torch.tensor([[0.1, 0.2, 0.05, 1, 0, 0, 0.1, 0.3, 0.07, -1, 0, 0]], dtype=torch.float64)
    f = CandidateFrame.from_context(s, FINGERS2, ground_z=0.01)
    assert torch.allclose(f.origin, torch.tensor([[0.1, 0.25, 0.01]], dtype=torch.float64))
    # x along index - thumb projected = +y world; so yaw = 90 degrees
    assert math.isclose(float(f.yaw[0]), math.pi / 2, abs_tol=1e-12)
    loc = f.context_to_local(s).reshape(2, 2, 3)
    # thumb at local -x, index at local +x, heights above the ground kept
    assert torch.allclose(loc[0, 0], torch.tensor([-0.05, 0.0, 0.04], dtype=torch.float64))
    assert torch.allclose(loc[1, 0], torch.tensor([0.05, 0.0, 0.06], dtype=torch.float64))


def test_degenerate_direction_falls_back_to_thumb_normal():
    # index straight above the thumb: use the thumb normal's horizontal part (world -x)
    s = torch.tensor([[0, 0, 0.02, -1, 0, 0.5, 0, 0, 0.05, 1, 0, 0]], dtype=torch.float64)
    f = CandidateFrame.from_context(s, FINGERS2)
    assert math.isclose(abs(float(f.yaw[0])), math.pi, abs_tol=1e-12)
    one = CandidateFrame.from_context(s[:, :6], ("thumb",))
    assert math.isclose(abs(float(one.yaw[0])), math.pi, abs_tol=1e-12)


def test_local_contexts_and_thetas_are_invariant_to_planar_motion():
    g = torch.Generator().manual_seed(1)
    s, theta = _contexts(40, g), _thetas(40, g)
    f = CandidateFrame.from_context(s, FINGERS2)
    for psi, t in [(0.7, (0.3, -0.2, 0.0)), (-2.5, (-1.0, 0.4, 0.0)), (3.1, (0.0, 0.0, 0.0))]:
        s2, th2 = _planar_motion(s, theta, psi, torch.tensor(t, dtype=torch.float64))
        f2 = CandidateFrame.from_context(s2, FINGERS2)
        assert torch.allclose(f2.context_to_local(s2), f.context_to_local(s), atol=1e-12)
        a, b = f2.theta_to_local(th2), f.theta_to_local(theta)
        assert torch.allclose(a[:, :6], b[:, :6], atol=1e-12)
        dq_minus = (a[:, 6:] - b[:, 6:]).abs().amax(1)
        dq_plus = (a[:, 6:] + b[:, 6:]).abs().amax(1)
        same = torch.minimum(dq_minus, dq_plus)  # q and -q are one rotation
        assert bool((same < 1e-12).all())


def test_a_vertical_shift_is_not_absorbed():
    g = torch.Generator().manual_seed(2)
    s = _contexts(5, g)
    lifted = s.reshape(5, 2, 2, 3).clone()
    lifted[:, :, 0, 2] += 0.1
    f = CandidateFrame.from_context(s, FINGERS2)
    f2 = CandidateFrame.from_context(lifted.reshape(5, 12), FINGERS2)
    d = f2.context_to_local(lifted.reshape(5, 12)) - f.context_to_local(s)
    assert torch.allclose(d.reshape(5, 2, 2, 3)[:, :, 0, 2], torch.full((5, 2), 0.1,
                                                                        dtype=torch.float64))


def test_single_frame_broadcasts_and_bad_inputs_raise():
    g = torch.Generator().manual_seed(3)
    s = _contexts(1, g)
    f = CandidateFrame.from_context(s[0], FINGERS2)
    out = f.theta_to_local(_thetas(7, g))
    assert out.shape == (7, 10)
    f3 = CandidateFrame.from_context(_contexts(3, g), FINGERS2)
    with pytest.raises(ShapeError, match="3 frames"):
        f3.theta_to_local(_thetas(2, g))
    with pytest.raises(ShapeError, match="N x 12"):
        CandidateFrame.from_context(torch.zeros(2, 11), FINGERS2)
    with pytest.raises(NonFiniteError):
        CandidateFrame.from_context(torch.full((1, 12), float("nan")), FINGERS2)
    with pytest.raises(InputError):
        CandidateFrame.from_context(s, ("thumb", "pinky"))


def test_object_frame_is_the_clouds_centroid_for_every_candidate():
    g = torch.Generator().manual_seed(3)
    cloud = torch.rand(200, 3, generator=g, dtype=torch.float64) * 0.05 + torch.tensor(
        [0.6, -0.02, 0.0], dtype=torch.float64)
    ctx = torch.rand(5, 12, generator=g, dtype=torch.float64)
    frames = make_frames(ctx, ("thumb", "index"), "object", cloud.numpy())
    expected = torch.tensor([*cloud[:, :2].mean(0), 0.0], dtype=torch.float64)
    assert torch.allclose(frames.origin, expected.expand(5, 3), atol=1e-15)
    assert torch.equal(frames.yaw, torch.zeros(5, dtype=torch.float64))
    # a pure translation: grasp-to-via offsets, normals and orientations are unchanged
    theta = torch.rand(5, 10, generator=g, dtype=torch.float64)
    theta[:, 6:] = theta[:, 6:] / theta[:, 6:].norm(dim=1, keepdim=True)
    local = frames.theta_to_local(theta)
    assert torch.allclose(local[:, :3], theta[:, :3] - expected, atol=1e-15)
    assert torch.allclose(local[:, 6:], theta[:, 6:], atol=1e-15)
    assert torch.allclose(frames.theta_to_world(local), theta, atol=1e-14)
    s_local = frames.context_to_local(ctx)
    assert torch.allclose(s_local[:, 3:6], ctx[:, 3:6], atol=1e-15)
    assert torch.allclose(s_local[:, 6:9], ctx[:, 6:9] - expected, atol=1e-15)
    # moving the object (cloud and contacts together) leaves everything local unchanged
    shift = torch.tensor([0.013, -0.007, 0.0], dtype=torch.float64)
    moved = ctx.clone()
    moved[:, 0:3] += shift
    moved[:, 6:9] += shift
    f2 = make_frames(moved, ("thumb", "index"), "object", (cloud + shift).numpy())
    assert torch.allclose(f2.context_to_local(moved), s_local, atol=1e-14)
    with pytest.raises(InputError, match="cloud"):
        make_frames(ctx, ("thumb", "index"), "object")
