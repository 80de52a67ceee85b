"""One exception hierarchy for the whole package.

Every error raised on purpose by hgrasp_torch derives from :class:`HGraspError`, so a caller
can catch everything the framework raises with one ``except``. Messages say what was
expected, what came, and how to fix it. Subsystems add their own subclasses here (not in
their own modules) so the hierarchy stays in one place.

Hierarchy::

    HGraspError
    ├── InputError (also ValueError)          bad shapes, dtypes, NaN, out-of-range values
    │   ├── ShapeError
    │   ├── NonFiniteError
    │   ├── NotPSDError                        a covariance that is not positive semi-definite
    │   └── PointCloudError                    empty / NaN / too-small point clouds
    ├── ConfigError (also ValueError)          invalid configuration files or overrides
    ├── AssetError (also FileNotFoundError)    missing URDF, mesh or robot description
    ├── ModelFitError                          a GP fit that could not be recovered
    ├── PolicyUpdateError                      a policy update that could not be computed
    ├── KinematicsError
    │   └── UnreachableError                   IK could not reach a target within tolerance
    ├── SimulationError
    │   └── PhysicsBlowUpError                 non-finite or exploding physics state
    ├── JudgeError                             a judge that cannot answer (no terminal)
    └── RunStoreError                          a run directory that cannot be opened or resumed
"""

from __future__ import annotations

__all__ = [
    "HGraspError",
    "InputError",
    "ShapeError",
    "NonFiniteError",
    "NotPSDError",
    "PointCloudError",
    "ConfigError",
    "AssetError",
    "ModelFitError",
    "PolicyUpdateError",
    "KinematicsError",
    "UnreachableError",
    "SimulationError",
    "PhysicsBlowUpError",
    "JudgeError",
    "RunStoreError",
]


class HGraspError(Exception):
    """Base class of every error hgrasp_torch raises on purpose."""


class InputError(HGraspError, ValueError):
    """An argument has the wrong shape, dtype, or value."""


class ShapeError(InputError):
    """A tensor or array has the wrong number of dimensions or the wrong sizes."""


class NonFiniteError(InputError):
    """An input holds NaN or infinite values where finite ones are required."""


class NotPSDError(InputError):
    """A covariance matrix is not symmetric positive semi-definite."""


class PointCloudError(InputError):
    """A point cloud is empty, non-finite, or has too few points for the operation."""


class ConfigError(HGraspError, ValueError):
    """A configuration file or override is invalid."""


class AssetError(HGraspError, FileNotFoundError):
    """A URDF, mesh, robot description or other asset is missing or unreadable."""


class ModelFitError(HGraspError):
    """A model could not be fitted even after the recovery strategies were exhausted."""


class PolicyUpdateError(HGraspError):
    """A policy update could not be computed."""


class KinematicsError(HGraspError):
    """Forward or inverse kinematics failed."""


class UnreachableError(KinematicsError):
    """Inverse kinematics could not reach a target within tolerance."""


class SimulationError(HGraspError):
    """The simulator failed in a way that is not a normal grasp outcome."""


class PhysicsBlowUpError(SimulationError):
    """The physics state became non-finite or exploded."""


class JudgeError(HGraspError):
    """A judge of grasps cannot give its answers: a person's judge with no terminal to ask
    on (standard input closed or not a terminal), or input that ended mid-question."""


class RunStoreError(HGraspError):
    """A run directory or its database cannot be created, opened or resumed."""
