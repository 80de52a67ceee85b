"""Tests of the force-closure test and the L1 epsilon quality (hgrasp_torch.sim.quality)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

from hgrasp_torch.exceptions import NonFiniteError, ShapeError
from hgrasp_torch.sim.quality import contact_wrenches, grasp_quality, tangent_basis


def four_antipodal(r: float = 0.02, h: float = 0.015) -> tuple[np.ndarray, np.ndarray]:
    """Two antipodal pairs on a box's +-x faces, at heights +-h: a classic two-finger
    pad grasp (each pad modelled as two point contacts)."""
    p = np.array([[r, 0, h], [r, 0, -h], [-r, 0, h], [-r, 0, -h]], dtype=float)
    n = np.array([[-1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=float)
    return p, n


def three_finger_ring(r: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    ang = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    p = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(3)], axis=1)
    return p, -p / r


def lp_force_closure(w: np.ndarray) -> bool:
    """Independent oracle: origin strictly inside conv(w) iff rank 6 and a strictly positive
    convex combination of the wrenches sums to zero (max t s.t. W^T l = 0, sum l = 1, l >= t)."""
    if np.linalg.matrix_rank(w, tol=1e-9) < 6:
        return False
    k = w.shape[0]
    c = np.zeros(k + 1)
    c[-1] = -1.0  # maximise t
    a_eq = np.zeros((7, k + 1))
    a_eq[:6, :k] = w.T
    a_eq[6, :k] = 1.0
    b_eq = np.zeros(7)
    b_eq[6] = 1.0
    a_ub = np.hstack([-np.eye(k), np.ones((k, 1))])  # t - l_i <= 0
    res = linprog(c, A_ub=a_ub, b_ub=np.zeros(k), A_eq=a_eq, b_eq=b_eq,
                  bounds=[(0, None)] * k + [(None, None)])
    if res.status == 2:  # infeasible: the origin is not even in the hull
        return False
    assert res.success
    return bool(-res.fun > 1e-9)


def in_hull(w: np.ndarray, x: np.ndarray) -> bool:
    """LP feasibility: x = sum l_i w_i with l >= 0, sum l = 1."""
    k = w.shape[0]
    a_eq = np.vstack([w.T, np.ones((1, k))])
    b_eq = np.concatenate([x, [1.0]])
    res = linprog(np.zeros(k), A_eq=a_eq, b_eq=b_eq, bounds=[(0, None)] * k)
    return res.status == 0


def test_antipodal_with_friction_is_force_closure() -> None:
    p, n = four_antipodal()
    q = grasp_quality(p, n, friction=0.5, center=np.zeros(3), torque_scale=0.02)
    assert q.force_closure
    assert q.epsilon > 0.0


def test_three_finger_ring_is_force_closure_and_tensor_input() -> None:
    p, n = three_finger_ring()
    q = grasp_quality(torch.tensor(p), torch.tensor(n), 0.8, torch.zeros(3), 0.03)
    assert q.force_closure and q.epsilon > 0


@pytest.mark.parametrize("maker", [four_antipodal, three_finger_ring])
def test_frictionless_is_not_force_closure(maker) -> None:
    p, n = maker()
    q = grasp_quality(p, n, friction=0.0, center=np.zeros(3), torque_scale=0.02)
    assert not q.force_closure
    assert q.epsilon == 0.0


def test_two_point_contacts_cannot_resist_torque_about_their_axis() -> None:
    p = np.array([[0.02, 0, 0], [-0.02, 0, 0]])
    n = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    for mu in (0.0, 0.5, 2.0):
        q = grasp_quality(p, n, mu, np.zeros(3), 0.02)
        assert not q.force_closure and q.epsilon == 0.0


def test_one_sided_contacts_are_not_force_closure() -> None:
    # All normals push the same way: nothing resists a pull in +x.
    p = np.array([[0.02, 0.01 * i, 0.01 * j] for i in (-1, 1) for j in (-1, 1)])
    n = np.tile([-1.0, 0, 0], (4, 1))
    q = grasp_quality(p, n, 0.5, np.zeros(3), 0.02)
    assert not q.force_closure


def test_degenerate_inputs_do_not_crash() -> None:
    empty = grasp_quality(np.zeros((0, 3)), np.zeros((0, 3)), 1.0, np.zeros(3), 0.02)
    assert empty == (0.0, False)
    # The same contact repeated: a flat (rank-deficient) wrench set.
    p = np.tile([[0.02, 0.0, 0.0]], (10, 1))
    n = np.tile([[-1.0, 0.0, 0.0]], (10, 1))
    assert not grasp_quality(p, n, 1.0, np.zeros(3), 0.02).force_closure


@pytest.mark.parametrize("maker", [four_antipodal, three_finger_ring])
def test_matches_lp_force_closure_oracle(maker) -> None:
    rng = np.random.default_rng(0)
    p0, n0 = maker()
    for _ in range(10):
        p = p0 + rng.normal(scale=0.004, size=p0.shape)
        n = n0 + rng.normal(scale=0.3, size=n0.shape)
        mu = float(rng.uniform(0.0, 1.0))
        w = contact_wrenches(p, n, mu, np.zeros(3), 0.02)
        q = grasp_quality(p, n, mu, np.zeros(3), 0.02)
        assert q.force_closure == lp_force_closure(w)


def test_epsilon_is_the_inscribed_ball_radius() -> None:
    """Independent check by LP: a ball just inside epsilon lies in the hull in every sampled
    direction, and the support function min over directions is never below epsilon."""
    p, n = four_antipodal()
    mu = 0.6
    w = contact_wrenches(p, n, mu, np.zeros(3), 0.02)
    q = grasp_quality(p, n, mu, np.zeros(3), 0.02)
    assert q.force_closure
    rng = np.random.default_rng(1)
    u = rng.normal(size=(2000, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    support = (u @ w.T).max(axis=1)
    assert support.min() >= q.epsilon - 1e-9
    for d in u[:25]:
        assert in_hull(w, 0.999 * q.epsilon * d)
    # In the direction of the closest facet, a point slightly beyond epsilon is outside:
    # find it as the sampled direction with the smallest support, refined by the hull's
    # own closest-facet normal from an independent Qhull call on the same points.
    from scipy.spatial import ConvexHull

    eq = ConvexHull(w).equations
    a = eq[np.argmin(-eq[:, -1]), :6]
    assert not in_hull(w, 1.01 * q.epsilon * a)
    assert in_hull(w, 0.99 * q.epsilon * a)


def test_epsilon_invariant_to_rigid_motion() -> None:
    rng = np.random.default_rng(2)
    p, n = four_antipodal()
    center = np.array([0.001, -0.002, 0.003])
    q0 = grasp_quality(p, n, 0.7, center, 0.025)
    for _ in range(5):
        rot = Rotation.random(random_state=rng).as_matrix()
        t = rng.normal(size=3)
        q = grasp_quality(p @ rot.T + t, n @ rot.T, 0.7, center @ rot.T + t, 0.025)
        assert q.force_closure
        # The cone edges' tangent basis differs after rotation, so the linearised cones
        # are rotated about their normals: equality holds to the linearisation's spread.
        assert q.epsilon == pytest.approx(q0.epsilon, rel=0.08)


def test_epsilon_invariant_to_rigid_motion_exactly_with_many_edges() -> None:
    rng = np.random.default_rng(3)
    p, n = three_finger_ring()
    q0 = grasp_quality(p, n, 0.5, np.zeros(3), 0.03, num_cone_edges=64)
    rot = Rotation.random(random_state=rng).as_matrix()
    t = np.array([0.3, -0.2, 0.5])
    q = grasp_quality(p @ rot.T + t, n @ rot.T, 0.5, t, 0.03, num_cone_edges=64)
    assert q.epsilon == pytest.approx(q0.epsilon, rel=5e-3)


def test_epsilon_grows_with_friction() -> None:
    p, n = four_antipodal()
    eps = [grasp_quality(p, n, mu, np.zeros(3), 0.02).epsilon for mu in (0.2, 0.4, 0.6, 0.9, 1.2)]
    assert all(b > a for a, b in zip(eps, eps[1:], strict=False))


def test_tangent_basis_is_orthonormal() -> None:
    rng = np.random.default_rng(4)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t1, t2 = tangent_basis(n)
    for a, b in ((t1, t2), (t1, n), (t2, n)):
        np.testing.assert_allclose((a * b).sum(1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t1, axis=1), 1.0)
    np.testing.assert_allclose(np.cross(t1, t2), n, atol=1e-12)


def test_bad_input_raises_typed_errors() -> None:
    with pytest.raises(ShapeError):
        grasp_quality(np.zeros((3, 2)), np.zeros((3, 2)), 1.0, np.zeros(3), 0.02)
    with pytest.raises(ShapeError):
        grasp_quality(np.zeros((3, 3)), np.ones((2, 3)), 1.0, np.zeros(3), 0.02)
    bad = np.ones((3, 3))
    bad[0, 0] = np.nan
    with pytest.raises(NonFiniteError):
        grasp_quality(bad, np.ones((3, 3)), 1.0, np.zeros(3), 0.02)
