"""Perception: point clouds, batched ICP, the contact database and grasp-location search.

Paper Section 3.2 (Algorithm 1, eq. 4, 5, 9). Everything works on point clouds given as
tensors (``n x 3``, world frame unless stated) and follows their device.

- :mod:`~hgrasp_torch.perception.cloud`       validation, normals, downsampling, outliers
- :mod:`~hgrasp_torch.perception.icp`         batched point-to-point ICP with a spatial index
"""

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
from hgrasp_torch.perception.icp import (
    ICPResult,
    TargetIndex,
    build_target_index,
    icp,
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
    "transform_points",
]
