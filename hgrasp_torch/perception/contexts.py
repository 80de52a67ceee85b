"""Contexts s as the policies and GPs see them, and contexts computed from a grasp's contacts.

A trial's candidates get their contexts from Algorithm 1 (:mod:`.candidates`); a
demonstration's context is computed from its finger contacts on its cloud, as perception
computes a candidate's (:func:`visible_contacts` -> a contact patch ->
:func:`context_from_patch`). Either is turned into what a policy or GP sees by
:func:`local_contexts`: the context in its candidate frame (:func:`.frames.make_frames`),
followed by the cloud's shape descriptors (:mod:`.descriptors`).

:func:`perceive_demonstrations` runs Algorithm 1 on every demonstration's own cloud, so that
the learner can start from contexts as perception produces them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from hgrasp_torch.environment import (
    FINGERS,
    DemonstrationLike,
    GraspType,
    Observation,
    RolloutResult,
)
from hgrasp_torch.exceptions import HGraspError
from hgrasp_torch.perception.candidates import find_candidates_by_type
from hgrasp_torch.perception.database import ContactDatabase, ContactPatch
from hgrasp_torch.perception.frames import CandidateFrame, make_frames

__all__ = [
    "Example",
    "context_from_patch",
    "finger_contacts",
    "local_contexts",
    "perceive_demonstrations",
    "visible_contacts",
]

#: One example of a grasp type: ``(s_local, theta_local, R, success)``.
Example = tuple[torch.Tensor, torch.Tensor, float, bool]


def local_contexts(frames: CandidateFrame, contexts_world: torch.Tensor, points: Any,
                   descriptors: Sequence[str]) -> torch.Tensor:
    """The contexts s the policies and GPs see: ``N x (6F + k)``.

    Each world-frame context (``N x 6F``, eq. 9) in its candidate frame, followed by the
    ``k`` descriptors of the observed cloud ``points`` named in ``descriptors``
    (:func:`~hgrasp_torch.perception.descriptors.cloud_descriptors`; the same for every row:
    they describe the object, not the candidate).
    """
    s = frames.context_to_local(contexts_world).reshape(len(contexts_world), -1)
    if not descriptors:
        return s
    from hgrasp_torch.perception.descriptors import cloud_descriptors

    d = torch.as_tensor(cloud_descriptors(points, descriptors), dtype=s.dtype)
    return torch.cat([s, d.expand(len(s), -1)], dim=1)


def finger_contacts(result: RolloutResult) -> dict[str, np.ndarray]:
    """Contacts per finger name (palm and unknown links dropped), world frame."""
    if result.contacts is None:
        return {}
    return {f: np.asarray(p, dtype=float) for f, p in result.contacts.by_finger().items()
            if f in FINGERS and len(p)}


def visible_contacts(obs: Observation, contacts: Mapping[str, np.ndarray], radius: float,
                     snap: float) -> dict[str, np.ndarray]:
    """Contacts moved onto the observed cloud where the camera did not see them.

    A finger that touched the object on its unseen side (a power grasp wraps below a
    sphere's equator, out of the camera's view) has no observed points near its contacts, so
    no contact patch or context can be computed there. Each such contact (no cloud point
    within ``radius``) is replaced by its nearest cloud point if that is within ``snap``
    (the patch then describes the visible surface next to where the finger touched);
    contacts farther than ``snap`` from the cloud are dropped, and a finger left with none,
    or with fewer than 3 observed points within ``radius`` of its contacts, is dropped.
    """
    pts = np.asarray(obs.points, dtype=float)
    out = {}
    for f, c in contacts.items():
        c = np.asarray(c, dtype=float).reshape(-1, 3)
        d2 = ((c[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
        j = d2.argmin(axis=1)
        d = np.sqrt(d2[np.arange(len(c)), j])
        moved = np.where((d > radius)[:, None], pts[j], c)
        keep = d <= snap
        if not keep.any():
            continue
        out[f] = moved[keep]
    # The database gives each observed point to its nearest finger (within radius) and needs
    # 3 points per finger region: drop fingers that end up with fewer, until none do.
    while out:
        names = list(out)
        dmin = np.stack([np.sqrt(((pts[:, None, :] - out[f][None]) ** 2).sum(-1)).min(1)
                         for f in names], 1)
        label = dmin.argmin(1)
        inside = dmin.min(1) <= radius
        counts = np.bincount(label[inside], minlength=len(names))
        bad = [names[i] for i in range(len(names)) if counts[i] < 3]
        if not bad:
            break
        for f in bad:
            del out[f]
    return out


def context_from_patch(patch: ContactPatch, fingers: Sequence[str]) -> np.ndarray:
    """``6F`` context (eq. 9) ``[x_center^f, n_center^f, ...]`` of a world-frame patch."""
    parts = []
    for f in fingers:  # region centre (mean of its cloud points), as find_grasp_candidates
        parts.append(_np(patch.finger_points(f)).reshape(-1, 3).mean(axis=0))
        parts.append(_np(patch.normal(f)).reshape(3))
    return np.concatenate(parts).astype(float)


def perceive_demonstrations(
    demonstrations: Sequence[DemonstrationLike], database: ContactDatabase,
    num_candidates: int, *, fingers: Sequence[str], frame: str,
    descriptors: Sequence[str] = (), screen_keep: int | None = 3, seed: int = 0,
) -> dict[int, dict[int, list[Example]]]:
    """Each demonstration seen as a trial sees it: its candidates from Algorithm 1.

    Algorithm 1 runs on every demonstration's own cloud with ``database`` (the
    demonstrations' contact patches) and ``num_candidates`` seed points, for the
    demonstrated grasp type only; demonstration ``k``'s search draws from a generator
    seeded with ``seed + k``. Every candidate found becomes one example
    ``(s_local, theta_local, R, success)`` of that demonstration: the demonstrated
    world-frame theta expressed in the candidate's frame (:func:`make_frames` with
    ``frame``), with the candidate's context (:func:`local_contexts` with ``descriptors``).
    The rollout is the same physical grasp, so its return is the demonstration's.

    Returns:
        Per grasp type value, per demonstration index (in ``demonstrations``), its examples.
    """
    fingers = tuple(fingers)
    ds = 6 * len(fingers)
    out: dict[int, dict[int, list[Example]]] = {}
    for k, demo in enumerate(demonstrations):
        g = GraspType.parse(demo.grasp_type)
        obs: Observation = demo.observation
        normals = None if obs.normals is None else torch.as_tensor(
            np.asarray(obs.normals, dtype=float))
        try:
            found = find_candidates_by_type(
                torch.as_tensor(np.asarray(obs.points, dtype=float)), database,
                num_candidates, [g], fingers=fingers,
                generator=torch.Generator().manual_seed(int(seed + k)), normals=normals,
                camera_position=obs.camera_position, screen_keep=screen_keep)
        except HGraspError:  # a cloud Algorithm 1 cannot search: no extra examples
            continue
        if g not in found:
            continue
        ctx = np.asarray(_np(found[g].contexts), dtype=float).reshape(-1, ds)
        ctx = ctx[np.all(np.isfinite(ctx), axis=1)]
        if len(ctx) == 0:
            continue
        frames = make_frames(torch.as_tensor(ctx), fingers, frame, obs.points)
        s_local = local_contexts(frames, torch.as_tensor(ctx), obs.points, descriptors)
        theta = torch.as_tensor(np.asarray(demo.theta, dtype=float)).reshape(1, -1)
        th_local = frames.theta_to_local(theta.expand(len(ctx), -1)).reshape(len(ctx), -1)
        res: RolloutResult = demo.result
        out.setdefault(int(g), {})[k] = [
            (s_local[i].to(torch.float64).clone(), th_local[i].to(torch.float64).clone(),
             float(res.ret), bool(res.success)) for i in range(len(ctx))]
    return out


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)
