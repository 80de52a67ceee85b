"""Perception: point clouds, batched ICP, the contact database and grasp-location search.

Paper Section 3.2 (Algorithm 1, eq. 4, 5, 9). Everything works on point clouds given as
tensors (``n x 3``, world frame unless stated) and follows their device.

- :mod:`~hgrasp_torch.perception.cloud`       validation, normals, downsampling, outliers
- :mod:`~hgrasp_torch.perception.icp`         batched point-to-point ICP, coarse to fine
- :mod:`~hgrasp_torch.perception.icp_index`   its targets' spatial index, nearest neighbours
- :mod:`~hgrasp_torch.perception.icp_fit`     its rigid fits (Kabsch, point-to-plane)
- :mod:`~hgrasp_torch.perception.database`    the contact database D_contact per grasp type
- :mod:`~hgrasp_torch.perception.candidates`  Algorithm 1 and the contexts s of eq. 9
- :mod:`~hgrasp_torch.perception.frames`      the candidate-local frame of s and theta
- :mod:`~hgrasp_torch.perception.contexts`    contexts as policies see them; contexts of
  demonstrations (from their contacts, and from Algorithm 1 on their clouds)

Typical use in a trial::

    db = ContactDatabase(radius=0.01)            # or ContactDatabase.load(run / "contacts.npz")
    # after a successful grasp (and for each demonstration):
    db.add(g, obs.points, result.contacts.by_finger(), object_pose=obs.object_pose)
    cands = find_grasp_candidates(obs.points, db, 30, grasp_type=g,
                                  camera_position=obs.camera_position, generator=gen)
    frame = CandidateFrame.from_context(cands.contexts)      # N frames
    s_local = frame.context_to_local(cands.contexts)         # N x 12, what the policy sees
    theta_world = frame.theta_to_world(theta_local)          # N x 10, what execute() takes
    db.save(run / "contacts.npz")
"""

from hgrasp_torch.perception.candidates import (
    GraspCandidates,
    context_dim,
    find_candidates_by_type,
    find_grasp_candidates,
    warm_up,
)
from hgrasp_torch.perception.cloud import (
    OutlierResult,
    as_cloud,
    estimate_normals,
    knn,
    orient_normals,
    pad_clouds,
    remove_radius_outliers,
    remove_statistical_outliers,
    voxel_downsample,
)
from hgrasp_torch.perception.contexts import (
    context_from_patch,
    finger_contacts,
    local_contexts,
    perceive_demonstrations,
    visible_contacts,
)
from hgrasp_torch.perception.database import (
    AddResult,
    ContactDatabase,
    ContactPatch,
)
from hgrasp_torch.perception.frames import CandidateFrame, make_frames, quaternion_multiply
from hgrasp_torch.perception.icp import ICPResult, icp
from hgrasp_torch.perception.icp_fit import transform_points
from hgrasp_torch.perception.icp_index import (
    TargetIndex,
    build_target_index,
    nearest_neighbors,
)

__all__ = [
    "OutlierResult",
    "as_cloud",
    "estimate_normals",
    "knn",
    "orient_normals",
    "pad_clouds",
    "remove_radius_outliers",
    "remove_statistical_outliers",
    "voxel_downsample",
    "ICPResult",
    "TargetIndex",
    "build_target_index",
    "icp",
    "nearest_neighbors",
    "transform_points",
    "AddResult",
    "ContactDatabase",
    "ContactPatch",
    "GraspCandidates",
    "context_dim",
    "find_candidates_by_type",
    "find_grasp_candidates",
    "warm_up",
    "CandidateFrame",
    "make_frames",
    "quaternion_multiply",
    "context_from_patch",
    "finger_contacts",
    "local_contexts",
    "perceive_demonstrations",
    "visible_contacts",
]
