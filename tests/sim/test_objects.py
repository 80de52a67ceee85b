"""Tests of object specs, sets and their primitive geometry (hgrasp_torch.sim.objects)."""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import AssetError, ConfigError
from hgrasp_torch.sim.objects import (
    TRAINING_OBJECTS,
    TRANSFER_OBJECTS,
    ObjectSpec,
    get_object,
    training_objects,
)


def test_training_set_has_two_objects_per_type() -> None:
    assert len(TRAINING_OBJECTS) == 6
    for g in GraspType:
        assert len(training_objects(g)) == 2


def test_transfer_set_has_ten_unseen_objects() -> None:
    assert len(TRANSFER_OBJECTS) == 10
    names = {o.name for o in TRANSFER_OBJECTS}
    assert not names & {o.name for o in TRAINING_OBJECTS}
    assert len({o.shape for o in TRANSFER_OBJECTS}) >= 4


def test_missing_files_raise_asset_error(tmp_path) -> None:
    with pytest.raises(AssetError):
        ObjectSpec.from_urdf(tmp_path / "nope.urdf")
    with pytest.raises(AssetError):
        ObjectSpec.from_mesh(tmp_path / "nope.obj", mass=0.1)
    with pytest.raises(AssetError):
        ObjectSpec("x", "mesh", path=tmp_path / "nope.obj")
    assert issubclass(AssetError, FileNotFoundError)


def test_invalid_specs_raise_config_error() -> None:
    with pytest.raises(ConfigError):
        ObjectSpec("x", "cylinder", (0.01,))
    with pytest.raises(ConfigError):
        ObjectSpec("x", "box", (0.01, -0.01, 0.02))
    with pytest.raises(ConfigError):
        ObjectSpec("x", "sphere", (0.02,), mass=0.0)
    with pytest.raises(ConfigError):
        ObjectSpec("x", "torus", (0.02,))
    with pytest.raises(ConfigError):
        get_object("no-such-object")


@pytest.mark.parametrize(
    "spec, point, dist",
    [
        (ObjectSpec("s", "sphere", (0.03,)), [0.05, 0, 0], 0.02),
        (ObjectSpec("s", "sphere", (0.03,)), [0.0, 0.01, 0], 0.02),
        (ObjectSpec("b", "box", (0.01, 0.02, 0.03)), [0.03, 0, 0], 0.02),
        (ObjectSpec("b", "box", (0.01, 0.02, 0.03)), [0.0, 0.0, 0.0], 0.01),
        (ObjectSpec("b", "box", (0.01, 0.02, 0.03)), [0.02, 0.03, 0.0], np.sqrt(2) * 0.01),
        (ObjectSpec("c", "cylinder", (0.01, 0.1)), [0.03, 0, 0.0], 0.02),
        (ObjectSpec("c", "cylinder", (0.01, 0.1)), [0.0, 0, 0.08], 0.03),
        (ObjectSpec("c", "cylinder", (0.01, 0.1), lying=True), [0.08, 0, 0.0], 0.03),
        (ObjectSpec("k", "capsule", (0.01, 0.1)), [0.0, 0, 0.07], 0.01),
    ],
)
def test_surface_distance_closed_forms(spec: ObjectSpec, point, dist: float) -> None:
    assert spec.surface_distance(np.array([point]))[0] == pytest.approx(dist, abs=1e-12)


def test_pybullet_data_meshes_resolve() -> None:
    for o in TRANSFER_OBJECTS:
        if o.shape in ("urdf", "mesh"):
            assert o.path is not None and o.path.is_file()
