"""Perception: point clouds, batched ICP, the contact database and grasp-location search.

Paper Section 3.2 (Algorithm 1, eq. 4, 5, 9). Everything works on point clouds given as
tensors (``n x 3``, world frame unless stated) and follows their device.

- :mod:`~hgrasp_torch.perception.cloud`       validation, normals, downsampling, outliers
- :mod:`~hgrasp_torch.perception.icp`         batched point-to-point ICP with a spatial index
- :mod:`~hgrasp_torch.perception.database`    the contact database D_contact per grasp type
- :mod:`~hgrasp_torch.perception.candidates`  Algorithm 1 and the contexts s of eq. 9
- :mod:`~hgrasp_torch.perception.frames`      the candidate-local frame of s and theta
"""

from hgrasp_torch.perception.candidates import (
    GraspCandidates,
    context_dim,
    find_grasp_candidates,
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
from hgrasp_torch.perception.database import (
    AddResult,
    ContactDatabase,
    ContactPatch,
    pose_to_matrix,
)
from hgrasp_torch.perception.frames import CandidateFrame, quaternion_multiply
from hgrasp_torch.perception.icp import (
    ICPResult,
    TargetIndex,
    build_target_index,
    icp,
    nearest_neighbors,
    transform_points,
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
    "pose_to_matrix",
    "GraspCandidates",
    "context_dim",
    "find_grasp_candidates",
    "CandidateFrame",
    "quaternion_multiply",
]
