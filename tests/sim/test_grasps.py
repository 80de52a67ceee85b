"""Grasp-file parsing and the scripted operator's rules (hgrasp_torch.sim.grasps)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.geometry import quat_to_matrix_array
from hgrasp_torch.kinematics import RobotDescription
from hgrasp_torch.sim.grasps import (
    GraspRecipe,
    ObjectGeometry,
    load_recipes,
    scripted_theta,
)

JOINTS = ("rh_WRJ2", "rh_WRJ1", "rh_FFJ3", "rh_FFJ2", "rh_THJ1")


def _entry(**kw):
    e = {"wrist": {"rh_WRJ1": -0.6}, "efforts": {"default": 2.0, "TH": 3.0},
         "preshape": {"rh_FFJ3": 0.2},
         "stages": [{"duration": 0.3, "ramp": 0.5, "targets": {"rh_FFJ3": 1.0}},
                    {"duration": 0.2, "targets": {"rh_THJ1": 0.5}}],
         "approach": {"rule": "palm_on_top", "object_in_palm": [0.01, 0.075]}}
    e.update(kw)
    return e


def test_shipped_grasp_file_parses_for_all_types() -> None:
    desc = RobotDescription.load("iiwa_shadow")
    from hgrasp_torch.kinematics import RobotModel

    model = RobotModel(desc)
    rec = load_recipes(desc.grasps(), model.hand_joint_names)
    assert set(rec) == set(GraspType)
    for r in rec.values():
        assert r.efforts.shape == (model.n_hand,) and np.all(r.efforts > 0)
        assert r.closing_duration > 0


def test_stage_targets_accumulate() -> None:
    r = GraspRecipe.from_mapping(GraspType.POWER, _entry(), JOINTS)
    t1, t2 = r.stage_targets()
    assert t1[JOINTS.index("rh_FFJ3")] == 1.0 and t1[JOINTS.index("rh_THJ1")] == 0.0
    assert t2[JOINTS.index("rh_FFJ3")] == 1.0 and t2[JOINTS.index("rh_THJ1")] == 0.5
    assert t2[JOINTS.index("rh_WRJ1")] == -0.6
    assert r.efforts[JOINTS.index("rh_THJ1")] == 3.0 and r.efforts[0] == 2.0


@pytest.mark.parametrize(
    "bad",
    [
        {"preshape": {"rh_XXJ1": 0.1}},
        {"efforts": {"ZZ": 1.0}},
        {"efforts": {"default": 1.0, "TH": -1.0}},
        {"stages": []},
        {"stages": [{"duration": 0.0, "targets": {}}]},
        {"approach": {"rule": "teleport"}},
    ],
)
def test_invalid_entries_raise_config_error(bad) -> None:
    with pytest.raises(ConfigError):
        GraspRecipe.from_mapping(GraspType.POWER, _entry(**bad), JOINTS)


def test_limits_are_checked() -> None:
    with pytest.raises(ConfigError):
        GraspRecipe.from_mapping(GraspType.POWER, _entry(), JOINTS, limits={"rh_FFJ3": (0, 0.5)})


def test_unknown_grasp_type_in_file() -> None:
    with pytest.raises(ConfigError):
        load_recipes({"hook": _entry()}, JOINTS)


def test_scripted_rules_place_the_palm_as_documented() -> None:
    data = yaml.safe_load(open(RobotDescription.load("iiwa_shadow").grasps_file))
    from hgrasp_torch.kinematics import RobotModel

    names = RobotModel("iiwa_shadow").hand_joint_names
    rec = load_recipes(data, names)
    geo = ObjectGeometry(center=np.array([0.6, 0.0, 0.06]), top=0.12, half_width=0.015, yaw=0.3)
    tool_p, tool_q = np.zeros(3), np.array([1.0, 0, 0, 0])  # tool = palm frame
    for r in rec.values():
        th = scripted_theta(r, geo, tool_p, tool_q)
        assert th.shape == (10,)
        rot = quat_to_matrix_array(th[6:])
        if r.approach["rule"] == "side_wrap":
            assert th[2] == pytest.approx(r.approach["palm_height"])
            np.testing.assert_allclose(rot[:, 0], [0, 0, 1], atol=1e-12)  # thumb up
            local = rot.T @ (geo.center - th[:3])
            assert local[2] == pytest.approx(r.approach["along"])
            assert local[1] == pytest.approx(-(geo.half_width + r.approach["gap"]))
        else:
            np.testing.assert_allclose(rot[:, 1], [0, 0, 1], atol=1e-12)  # palm faces down
        if r.approach["rule"] == "pinch_from_above":
            target = geo.center + [0, 0, r.approach["above_center"]]
            np.testing.assert_allclose(th[:3] + rot @ r.approach["pinch_point"], target, atol=1e-12)
    # natural variation: different draws differ, the same seed repeats
    r = rec[GraspType.PRECISION]
    a = scripted_theta(r, geo, tool_p, tool_q, np.random.default_rng(1))
    b = scripted_theta(r, geo, tool_p, tool_q, np.random.default_rng(1))
    c = scripted_theta(r, geo, tool_p, tool_q, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-4
