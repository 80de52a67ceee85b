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
    PedestalSpec,
    SoftBodySpec,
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


# ---------------------------------------------------------------------- the soft object
def test_the_deformable_object_is_a_small_slippery_soft_bag() -> None:
    from hgrasp_torch.sim.objects import (
        DEFORMABLE_OBJECT,
        UNSEEN_WIDE_OBJECTS,
        read_vtk_points,
    )

    bag = get_object("deformable")
    assert bag is DEFORMABLE_OBJECT and bag.is_soft and not bag.is_primitive
    assert 2 * np.array(bag.size) == pytest.approx([0.12, 0.08, 0.05])
    assert 0.1 <= bag.mass <= 0.3 and bag.friction <= 0.5  # a bag of cables, slippery
    assert bag.path.name == "pillow_small.vtk" and len(read_vtk_points(bag.path)) == 131
    assert isinstance(bag.soft, SoftBodySpec) and bag.grasp_type is None
    learning_sets = TRAINING_OBJECTS + TRANSFER_OBJECTS + UNSEEN_WIDE_OBJECTS
    assert bag.name not in {o.name for o in learning_sets}  # only when named
    # its rest box stands in for primitive geometry
    assert bag.local_half_extents() == pytest.approx(bag.size)
    assert bag.surface_distance(np.array([[0.08, 0.0, 0.0]]))[0] == pytest.approx(0.02)


def test_scaled_vtk_fills_the_box_and_keeps_the_cells(tmp_path) -> None:
    from hgrasp_torch.sim.objects import read_vtk_points, scaled_vtk

    bag = get_object("deformable")
    out = scaled_vtk(bag.path, (0.06, 0.04, 0.025))
    pts = read_vtk_points(out)
    np.testing.assert_allclose(pts.min(0), [-0.06, -0.04, -0.025], atol=1e-8)
    np.testing.assert_allclose(pts.max(0), [0.06, 0.04, 0.025], atol=1e-8)
    src = read_vtk_points(bag.path)  # an affine image of the source, node for node
    span = np.ptp(src, axis=0)
    np.testing.assert_allclose((src - src.min(0)) / span, (pts - pts.min(0)) / np.ptp(pts, 0),
                               atol=1e-7)
    tail = lambda f: f.read_text().split("CELLS")[1]  # noqa: E731
    assert tail(out) == tail(bag.path)
    assert scaled_vtk(bag.path, (0.06, 0.04, 0.025)) == out  # written once
    assert scaled_vtk(bag.path, (0.05, 0.04, 0.025)) != out
    bad = tmp_path / "bad.vtk"
    bad.write_text("# vtk DataFile Version 2.0\nnothing\nASCII\n")
    with pytest.raises(AssetError):
        scaled_vtk(bad, (0.01, 0.01, 0.01))


def test_soft_specs_are_checked() -> None:
    bag = get_object("deformable")
    with pytest.raises(ConfigError):
        SoftBodySpec(model="jelly")
    with pytest.raises(ConfigError):
        SoftBodySpec(neo_hookean_mu=-1.0)
    with pytest.raises(ConfigError):
        SoftBodySpec(time_step=0.0)
    with pytest.raises(ConfigError):  # soft parameters on a rigid shape
        ObjectSpec("x", "box", (0.01, 0.01, 0.01), soft=SoftBodySpec())
    with pytest.raises(ConfigError):  # a soft body rests on the table
        bag.with_(pedestal=PedestalSpec())
    with pytest.raises(ConfigError):
        bag.with_(size=(0.06, 0.04))
    assert bag.with_(soft=None).soft == SoftBodySpec()  # the default parameters
    kw = SoftBodySpec(model="mass_spring", bending_stiffness=1.0).load_kwargs()
    assert kw["useMassSpring"] == 1 and kw["useBendingSprings"] == 1 and "useNeoHookean" not in kw
