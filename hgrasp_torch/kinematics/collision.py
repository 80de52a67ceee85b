"""The CHOMP obstacle cost of the paper's eq. 24-25 along planned grasp motions.

``c_obs(tau) = 1/2 int_0^1 int_B c(x_u(t)) ||d/dt x_u(t)|| du dt`` (eq. 24) with the local
cost (eq. 25, margin ``epsilon``, ``d`` the signed distance of body point ``u``)::

    c(d) = 0                          if d > epsilon
         = (d - epsilon)^2 / (2 eps)  if 0 <= d <= epsilon
         = -d + epsilon / 2           if d < 0

Erratum: the paper prints ``d + epsilon/2`` for ``d < 0``, which *decreases* with
penetration depth and is discontinuous at 0. CHOMP (Ratliff et al. 2009; Zucker et al. 2013),
which the paper cites, uses ``-d + epsilon/2``: continuous with the quadratic branch (value
``epsilon/2`` and slope ``-1`` at ``d = 0``) and growing with depth. That is what is
implemented.

Discretisation (documented, tested against the closed form): the body points are given at
``T`` samples of ``t`` in [0, 1]; the time integral is the trapezoid rule on ``c`` with the
speed from finite differences, ``||dx/dt|| dt ~ ||x_{t+1} - x_t||``, i.e.
``sum_t 0.5 (c_t + c_{t+1}) ||x_{t+1} - x_t||`` (independent of the time parameterisation,
as the integral is). The integral over the body is the mean over the ``B`` body points
(``reduction="mean"``, the body measure normalised to 1) or their sum (``"sum"``). Each body
point may carry a radius ``r_u``; its signed distance is ``d(x_u) - r_u`` (a sphere).

:class:`TrajectoryCollisionCost` plans the motion of a batch of candidate thetas (the means
of the lower-level policies, world frame) and evaluates the cost; :func:`make_cost_hook`
turns it into the acquisition's cost hook (``X: batch x q x d -> batch x q``).
:class:`SceneCollisionCost` is the cost against what a grasping scene holds: the table, the
observed object (its point cloud: the robot knows no more than it sees) and any known boxes,
with each candidate's approach posture, and the approach's clearance from the table and the
boxes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hgrasp_torch.environment import THETA_DIM
from hgrasp_torch.exceptions import ConfigError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import quat_to_matrix
from hgrasp_torch.kinematics.model import RobotModel
from hgrasp_torch.kinematics.sdf import (
    BoxSDF,
    PointCloudSDF,
    SignedDistance,
    table_sdf,
)
from hgrasp_torch.kinematics.trajectory import (
    JointPath,
    plan_grasp_motion,
    solve_joint_path,
    split_theta,
)

__all__ = [
    "chomp_local_cost",
    "chomp_obstacle_cost",
    "BodyPointPaths",
    "TrajectoryCollisionCost",
    "SceneCollisionCost",
    "SceneCost",
    "SCENE_OBSTACLES",
    "make_cost_hook",
]


def chomp_local_cost(d: Tensor, epsilon: float) -> Tensor:
    """Eq. 25 with CHOMP's penetration branch (see the module docstring): ``...`` -> ``...``."""
    if not epsilon > 0:
        raise ConfigError(f"epsilon must be > 0 (the margin in m), got {epsilon}")
    # With u = max(epsilon - d, 0) the three branches are Huber's function of u with
    # threshold epsilon, divided by epsilon: u^2 / (2 eps) for u <= eps, u - eps / 2 beyond.
    u = (epsilon - d).clamp_min(0)
    return (
        torch.nn.functional.huber_loss(u, torch.zeros_like(u), reduction="none", delta=epsilon)
        / epsilon
    )


def chomp_obstacle_cost(
    points: Tensor,
    signed_distance: SignedDistance,
    epsilon: float,
    *,
    radii: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    """CHOMP obstacle cost (eq. 24-25) of body-point trajectories.

    Args:
        points: ``batch x T x B x 3`` positions of ``B`` body points at ``T`` times spread over
            ``t`` in [0, 1] (``T >= 2``).
        signed_distance: maps ``... x 3`` points to ``...`` signed distances (m; negative
            inside obstacles).
        epsilon: margin (m), > 0.
        radii: optional ``B`` body-point radii subtracted from the signed distance.
        reduction: ``"mean"`` or ``"sum"`` over body points.

    Returns:
        ``batch`` costs, differentiable in ``points``.

    Raises:
        ShapeError: points is not ``batch x T x B x 3`` with ``T >= 2``.
        NonFiniteError: points hold NaN/inf.
        ConfigError: bad epsilon or reduction.
    """
    if points.dim() != 4 or points.shape[-1] != 3 or points.shape[1] < 2:
        raise ShapeError(
            f"points: expected batch x T x B x 3 with T >= 2, got {tuple(points.shape)}"
        )
    if not bool(torch.isfinite(points).all()):
        raise NonFiniteError("points hold NaN or infinite values; expected finite positions")
    if reduction not in ("mean", "sum"):
        raise ConfigError(f"reduction: expected 'mean' or 'sum', got {reduction!r}")
    d = signed_distance(points)
    if d.shape != points.shape[:-1]:
        raise ShapeError(
            f"signed_distance returned shape {tuple(d.shape)} for points of shape "
            f"{tuple(points.shape)}; expected {tuple(points.shape[:-1])}"
        )
    if radii is not None:
        r = torch.as_tensor(radii, dtype=points.dtype, device=points.device)
        if r.shape != (points.shape[2],):
            raise ShapeError(f"radii: expected {points.shape[2]}, got {tuple(r.shape)}")
        d = d - r
    return _integrate(d, points, epsilon, reduction)


def _integrate(d: Tensor, points: Tensor, epsilon: float, reduction: str) -> Tensor:
    """Eq. 24 from the signed distances ``d`` (``batch x T x B``) of the body points."""
    c = chomp_local_cost(d, epsilon)  # batch x T x B
    step = torch.linalg.vector_norm(points[:, 1:] - points[:, :-1], dim=-1)  # batch x (T-1) x B
    per_point = 0.5 * (0.5 * (c[:, 1:] + c[:, :-1]) * step).sum(1)  # batch x B (1/2 of eq. 24)
    return per_point.mean(-1) if reduction == "mean" else per_point.sum(-1)


class BodyPointPaths(NamedTuple):
    """Body-point trajectories of planned grasp motions.

    Attributes:
        points: ``batch x T x B x 3`` world positions.
        radii: ``B`` body-point radii.
        links: ``B`` link of each body point.
        reachable: ``batch`` whether the joint path was solved (always True for
            ``body="hand"``, which needs no IK).
        joint_path: the solved :class:`JointPath` (``body="full"``), else ``None``.
        via_times: ``batch`` normalised time at which each path passes its via point.
    """

    points: Tensor
    radii: Tensor
    links: tuple[str, ...]
    reachable: Tensor
    joint_path: JointPath | None
    via_times: Tensor | None = None


class TrajectoryCollisionCost:
    """Collision cost of candidate thetas: plan the motion, move the body points, integrate.

    Two levels of fidelity:

    - ``body="full"`` (default for a robot with an arm): :func:`plan_grasp_motion` +
      :func:`solve_joint_path` for the batch, then forward kinematics of every body point of
      the description (arm, forearm, hand) along the joint path. Candidates whose path cannot
      be solved get ``unreachable_cost``.
    - ``body="hand"``: a cheaper approximation without IK. The hand holds a fixed posture
      during the approach, so its body points are rigidly attached to the tool frame; they
      are moved along the task path directly. Arm links are not included.

    Args:
        model: the robot model.
        signed_distance: the scene's SDF (``... x 3 -> ...``); can be replaced per call.
        epsilon: CHOMP margin (m).
        num_points: ``T`` samples of the path.
        duration: path duration (s; affects nothing but the time stamps).
        body: ``"full"`` or ``"hand"``.
        q_hand: ``J_hand`` hand posture during the approach (default the hand's rest); a call
            may pass one posture per theta instead.
        q_seed: ``J_arm`` seed of the path's first IK (default the rest pose).
        unreachable_cost: cost given to candidates whose joint path fails (``inf`` keeps
            them from being selected by ``U - c``).
        reduction: ``"mean"`` or ``"sum"`` over body points.
        plan_kwargs: extra keyword arguments of :func:`plan_grasp_motion`.
        solve_kwargs: extra keyword arguments of :func:`solve_joint_path`.
    """

    def __init__(
        self,
        model: RobotModel,
        signed_distance: SignedDistance,
        epsilon: float = 0.02,
        *,
        num_points: int = 32,
        duration: float = 1.0,
        body: str | None = None,
        q_hand: Tensor | None = None,
        q_seed: Tensor | None = None,
        unreachable_cost: float = float("inf"),
        reduction: str = "mean",
        plan_kwargs: Mapping[str, Any] | None = None,
        solve_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        body = body or ("full" if model.n_arm else "hand")
        if body not in ("full", "hand"):
            raise ConfigError(f"body: expected 'full' or 'hand', got {body!r}")
        if body == "full" and model.n_arm == 0:
            raise ConfigError(
                f"robot {model.description.name!r} has no arm: use body='hand' (rigid hand)"
            )
        if not epsilon > 0:
            raise ConfigError(f"epsilon must be > 0, got {epsilon}")
        if not model.body_point_links:
            raise ConfigError(
                f"robot {model.description.name!r} has no body points; add 'body_points' to "
                f"{model.description.source}"
            )
        self.model = model
        self.signed_distance = signed_distance
        self.epsilon = float(epsilon)
        self.num_points = int(num_points)
        self.duration = float(duration)
        self.body = body
        self.q_hand = (
            model.hand_rest if q_hand is None
            else model.checked_tensor("q_hand", q_hand, model.n_hand)
        )
        self.q_seed = q_seed
        self.unreachable_cost = float(unreachable_cost)
        self.reduction = reduction
        self.plan_kwargs = dict(plan_kwargs or {})
        self.solve_kwargs = dict(solve_kwargs or {})
        if body == "hand":
            hand_links = model.hand_link_names
            keep = [i for i, lk in enumerate(model.body_point_links) if lk in hand_links]
            if not keep:
                raise ConfigError("no body points on hand links for body='hand'")
            self._keep = torch.tensor(keep, device=model.device)
            self._links = tuple(model.body_point_links[i] for i in keep)
            self._radii = model.body_point_radii[self._keep]
        else:
            self._links = model.body_point_links
            self._radii = model.body_point_radii
        self._tool_points_cache: dict[tuple[float, ...], Tensor] = {}

    def _tool_points(self, q_hand: Tensor) -> Tensor:
        """Hand body points in the tool frame at one posture (rigid during the approach)."""
        key = tuple(q_hand.tolist())
        if key not in self._tool_points_cache:
            q = self.model.full_q(None, q_hand)
            t_tool = self.model.tool_transform(q)
            pts = self.model.body_points(q)[self._keep]  # B x 3
            self._tool_points_cache[key] = (pts - t_tool[:3, 3]) @ t_tool[:3, :3]  # R^T (x - p)
        return self._tool_points_cache[key]

    def _postures(self, q_hand: Tensor | None, n: int) -> Tensor:
        """``J_hand`` (one for all) or ``n x J_hand`` hand postures."""
        if q_hand is None:
            return self.q_hand
        qh = self.model.checked_tensor("q_hand", q_hand, self.model.n_hand)
        if qh.dim() > 1:
            qh = qh.reshape(-1, self.model.n_hand)
            if qh.shape[0] != n:
                raise ShapeError(
                    f"q_hand: expected {self.model.n_hand} or one posture per theta "
                    f"({n} x {self.model.n_hand}), got {tuple(q_hand.shape)}"
                )
        return qh

    def body_point_paths(self, theta: Tensor, q_hand: Tensor | None = None) -> BodyPointPaths:
        """Plans the motions of ``batch x 10`` thetas and returns their body-point paths.

        Args:
            theta: ``batch x 10`` world-frame thetas.
            q_hand: ``J_hand`` or ``batch x J_hand`` approach postures (default: the one
                given at construction), e.g. each candidate's grasp-type pre-shape.
        """
        theta = self._theta(theta)
        n = theta.shape[0]
        qh = self._postures(q_hand, n)
        path = plan_grasp_motion(theta, self.num_points, self.duration, **self.plan_kwargs)
        groups: list[tuple[Tensor, Tensor]] = []  # (posture, candidate indices)
        if qh.dim() == 1:
            groups.append((qh, torch.arange(n, device=theta.device)))
        else:
            uniq, inv = torch.unique(qh, dim=0, return_inverse=True)
            groups = [(u, (inv == k).nonzero().squeeze(-1)) for k, u in enumerate(uniq)]
        if self.body == "hand":
            r = quat_to_matrix(path.quaternions)  # batch x T x 3 x 3
            local = torch.empty(n, len(self._links), 3, dtype=theta.dtype, device=theta.device)
            for u, idx in groups:
                local[idx] = self._tool_points(u)
            pts = torch.einsum("btij,buj->btui", r, local) + path.positions[:, :, None]
            ok = torch.ones(n, dtype=torch.bool, device=theta.device)
            return BodyPointPaths(pts, self._radii, self._links, ok, None, path.via_times)
        kwargs = {"q_seed": self.q_seed, "q_hand": qh, **self.solve_kwargs}
        jp = solve_joint_path(self.model, path, **kwargs)
        if len(groups) == 1:
            pts = self.model.arm_body_points(jp.q, groups[0][0])  # batch x T x B x 3
        else:
            pts = torch.empty(
                n, jp.q.shape[1], len(self._links), 3, dtype=theta.dtype, device=theta.device
            )
            for u, idx in groups:
                pts[idx] = self.model.arm_body_points(jp.q[idx], u)
        return BodyPointPaths(pts, self._radii, self._links, jp.success, jp, path.via_times)

    def __call__(
        self,
        theta: Tensor,
        signed_distance: SignedDistance | None = None,
        q_hand: Tensor | None = None,
    ) -> Tensor:
        """Costs of thetas: ``... x 10`` -> ``...`` (``unreachable_cost`` where no path).

        ``q_hand``: optional ``J_hand`` or ``... x J_hand`` approach postures (one per theta).
        """
        theta = torch.as_tensor(theta)
        if theta.dim() == 0 or theta.shape[-1] != THETA_DIM:
            raise ShapeError(f"theta: expected ... x {THETA_DIM}, got {tuple(theta.shape)}")
        shape = theta.shape[:-1]
        flat = theta.reshape(-1, THETA_DIM)
        if flat.shape[0] == 0:
            return flat.new_zeros(shape)
        bp = self.body_point_paths(flat, q_hand)
        cost = chomp_obstacle_cost(
            bp.points,
            signed_distance or self.signed_distance,
            self.epsilon,
            radii=bp.radii,
            reduction=self.reduction,
        )
        cost = torch.where(bp.reachable, cost, torch.full_like(cost, self.unreachable_cost))
        return cost.reshape(shape)

    def _theta(self, theta: Tensor) -> Tensor:
        theta = torch.as_tensor(theta, dtype=self.model.dtype, device=self.model.device)
        if theta.dim() == 1:
            theta = theta.unsqueeze(0)
        if theta.dim() != 2:
            raise ShapeError(f"theta: expected batch x {THETA_DIM}, got {tuple(theta.shape)}")
        split_theta(theta)  # validates shape, finiteness, quaternion
        return theta


#: What :class:`SceneCollisionCost` can count as obstacles.
SCENE_OBSTACLES = ("table", "object", "boxes")


class SceneCost(NamedTuple):
    """The collision cost of a batch of planned approaches and their clearance.

    Attributes:
        cost: ``batch`` eq. 24 against the obstacles counted (``unreachable_cost`` where the
            joint path could not be solved).
        clearance: ``batch`` the smallest signed distance (m) of any body point (its radius
            taken off) from the table and the boxes along the approach: negative where the
            planned motion would enter them. The object is left out: the hand is meant to
            reach it. ``inf`` when neither is counted.
    """

    cost: Tensor
    clearance: Tensor


class SceneCollisionCost:
    """Eq. 24-25 of grasp approaches against a grasping scene: the table, the object, boxes.

    Each candidate's motion is planned from its (world-frame) theta as the rollout plans it
    (start ``start_height`` above the via point, via, grasp), its body points carried along
    it at the candidate's approach posture (the grasp type's pre-shape: the hand holds it
    until the grasp pose), and the CHOMP cost integrated against the union of

    - ``"table"``: the half-space below ``table_height`` (the robot knows its table), for
      every body point but the fingers'. The palm, the wrist and the arm must not touch the
      table (the rollout ends a trial when the arm or a palm link does); fingertips may
      brush it, as a pinch near the table does;
    - ``"object"``: the observed point cloud with its outward normals
      (:class:`~hgrasp_torch.kinematics.sdf.PointCloudSDF`): the object as the camera saw
      it, nothing more. The arm, the forearm and the wrist count along the whole approach;
      the palm and the fingers until the via point, after which they are meant to reach
      the object (a power grasp ends with the palm on it: counting that would price every
      power grasp as a collision);
    - ``"boxes"``: the scene's known boxes (``k x 10`` rows, see
      :meth:`~hgrasp_torch.kinematics.sdf.BoxSDF.from_obstacles`), for every body point.

    ``body="hand"`` (the default) moves the hand's body points rigidly with the tool frame,
    with no IK: exact for the hand as long as the arm tracks the task path, which the
    rollout's IK does, and a few milliseconds for a trial's candidates. ``body="full"``
    solves each joint path and adds the arm's body points (about 5 ms a candidate).

    Args:
        model: the robot model (its description's ``body_points``).
        epsilon: the margin of eq. 25 (m).
        against: which of :data:`SCENE_OBSTACLES` count.
        table_height: the table top's height (m).
        body: ``"hand"`` or ``"full"``.
        num_points: samples of each path.
        start_height: the path's start above the via point (m), as the rollout plans it.
        reduction: ``"sum"`` or ``"mean"`` over body points (eq. 24's body integral).
        unreachable_cost: the cost of a candidate whose joint path fails (``body="full"``).
        cloud_neighbours: ``k`` of the cloud's signed distance (1: the nearest point).
    """

    def __init__(
        self,
        model: RobotModel,
        epsilon: float = 0.005,
        *,
        against: tuple[str, ...] = SCENE_OBSTACLES,
        table_height: float = 0.0,
        body: str = "hand",
        num_points: int = 32,
        start_height: float = 0.12,
        reduction: str = "sum",
        unreachable_cost: float = float("inf"),
        cloud_neighbours: int = 1,
    ) -> None:
        bad = [a for a in against if a not in SCENE_OBSTACLES]
        if bad or not against:
            raise ConfigError(
                f"against: expected one or more of {SCENE_OBSTACLES}, got {tuple(against)}")
        if reduction not in ("mean", "sum"):
            raise ConfigError(f"reduction: expected 'mean' or 'sum', got {reduction!r}")
        self.against = tuple(against)
        self.table_height = float(table_height)
        self.cloud_neighbours = int(cloud_neighbours)
        # the SDF is given per call; the placeholder is never evaluated
        self._paths = TrajectoryCollisionCost(
            model, table_sdf(self.table_height), epsilon, num_points=num_points, body=body,
            unreachable_cost=unreachable_cost, reduction=reduction,
            plan_kwargs={"start_height": float(start_height)},
            solve_kwargs={"generator": torch.Generator().manual_seed(0)} if body == "full"
            else None)
        self.epsilon = self._paths.epsilon
        d = model.description
        fingers = set()
        for f in d.fingers.values():
            fingers.update(f.links)
            fingers.add(f.tip)
        links = self._paths._links
        self._finger = torch.tensor([lk in fingers for lk in links])
        self._hand = torch.tensor([lk in fingers or lk in d.palm_links for lk in links])

    @property
    def model(self) -> RobotModel:
        return self._paths.model

    def __call__(
        self,
        theta: Tensor,
        *,
        q_hand: Tensor | None = None,
        cloud: Tensor | None = None,
        normals: Tensor | None = None,
        boxes: Tensor | None = None,
    ) -> SceneCost:
        """Costs and clearances of ``n x 10`` world-frame thetas.

        Args:
            theta: ``n x 10``.
            q_hand: ``J_hand`` or ``n x J_hand`` approach postures (default the hand's rest).
            cloud, normals: ``m x 3`` the observed object's points and outward normals
                (required when ``"object"`` counts and the cloud is not empty).
            boxes: ``k x 10`` known boxes (``None`` or empty: none).

        Raises:
            ShapeError, NonFiniteError: bad theta; PointCloudError: a cloud without normals.
        """
        theta = self._paths._theta(theta)
        n, dtype = theta.shape[0], theta.dtype
        if n == 0:
            empty = theta.new_zeros(0)
            return SceneCost(empty, empty)
        boxes_t = None if boxes is None else torch.as_tensor(boxes, dtype=dtype).reshape(-1, 10)
        bp = self._paths.body_point_paths(theta, q_hand)
        pts, radii = bp.points, bp.radii.to(dtype)
        inf = torch.tensor(float("inf"), dtype=dtype)
        near: list[Tensor] = []  # batch x T x B signed distances of what the clearance counts
        if "table" in self.against:
            d = table_sdf(self.table_height)(pts) - radii
            near.append(torch.where(self._finger.to(pts.device), inf, d))
        if "boxes" in self.against and boxes_t is not None and len(boxes_t):
            near.append(BoxSDF.from_obstacles(boxes_t)(pts) - radii)
        parts = list(near)
        if "object" in self.against and cloud is not None and len(cloud):
            if normals is None:
                from hgrasp_torch.exceptions import PointCloudError

                raise PointCloudError("the object's collision cost needs the cloud's normals")
            sdf = PointCloudSDF(torch.as_tensor(cloud, dtype=dtype),
                                torch.as_tensor(normals, dtype=dtype),
                                k=min(self.cloud_neighbours, len(cloud)), far=2 * self.epsilon)
            d = sdf(pts) - radii
            times = torch.linspace(0, 1, pts.shape[1], dtype=dtype)
            via = bp.via_times.to(dtype)
            after_via = times[None, :, None] > via[:, None, None]  # batch x T x 1
            parts.append(torch.where(after_via & self._hand.to(pts.device), inf, d))
        if parts:
            dist = parts[0]
            for extra in parts[1:]:
                dist = torch.minimum(dist, extra)
            cost = _integrate(dist, pts, self.epsilon, self._paths.reduction)
        else:
            cost = theta.new_zeros(n)
        cost = torch.where(bp.reachable, cost, torch.full_like(cost, self._paths.unreachable_cost))
        if near:
            d = near[0]
            for extra in near[1:]:
                d = torch.minimum(d, extra)
            clearance = d.reshape(n, -1).amin(-1)
        else:
            clearance = torch.full((n,), float("inf"), dtype=dtype)
        return SceneCost(cost, clearance)


def make_cost_hook(
    theta_of: Callable[[Tensor], Tensor],
    cost: Callable[[Tensor], Tensor],
    weight: float = 1.0,
) -> Callable[[Tensor], Tensor]:
    """The acquisition's cost hook ``c_add(X)`` (eq. 23) from a theta map and a cost.

    The acquisition evaluates ``U(X) - c_add(X)`` on candidates ``X: batch x q x d``. This
    side stays generic: ``theta_of`` maps each candidate to the *mean theta of its
    lower-level policy in the world frame* (the learner knows how: for candidate (s, g) it
    takes ``pi_l^g``'s mean at context s and converts it from the candidate frame to the
    world), and ``cost`` (e.g. a :class:`TrajectoryCollisionCost`) maps ``n x 10`` thetas to
    ``n`` costs.

    Args:
        theta_of: ``batch x q x d -> batch x q x 10`` (world-frame mean thetas).
        cost: ``n x 10 -> n``.
        weight: multiplies the cost (the configuration's collision weight).

    Returns:
        ``hook(X) -> batch x q`` in X's dtype.
    """
    if not weight >= 0:
        raise ConfigError(f"weight must be >= 0, got {weight}")

    def hook(x: Tensor) -> Tensor:
        theta = theta_of(x)
        if theta.shape[:-1] != x.shape[:-1] or theta.shape[-1] != THETA_DIM:
            raise ShapeError(
                f"theta_of returned {tuple(theta.shape)} for X of shape {tuple(x.shape)}; "
                f"expected {tuple(x.shape[:-1]) + (THETA_DIM,)}"
            )
        c = cost(theta.reshape(-1, THETA_DIM)).reshape(x.shape[:-1])
        return (weight * c).to(dtype=x.dtype, device=x.device)

    return hook
