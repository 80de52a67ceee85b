import numpy as np
import pytest

from hgrasp_torch.environment import ContactSet, GraspType, Outcome, RolloutResult


@pytest.mark.parametrize(
    ("value", "expected"),
    [("medium_wrap", GraspType.MEDIUM_WRAP), ("Power", GraspType.POWER), (0, GraspType.PRECISION),
     (GraspType.POWER, GraspType.POWER), ("medium-wrap", GraspType.MEDIUM_WRAP)],
)
def test_grasp_type_parse(value, expected):
    assert GraspType.parse(value) is expected


def test_grasp_type_parse_rejects_unknown():
    with pytest.raises(ValueError, match="unknown grasp type"):
        GraspType.parse("pinchy")


def test_contacts_grouped_by_finger_keep_every_point():
    pts = np.arange(15, dtype=float).reshape(5, 3)
    cs = ContactSet(points=pts, normals=np.zeros((5, 3)),
                    fingers=("thumb", "index", "thumb", "palm", "index"), forces=np.ones(5))
    groups = cs.by_finger()
    assert sorted(groups) == ["index", "palm", "thumb"]
    np.testing.assert_array_equal(groups["thumb"], pts[[0, 2]])
    assert sum(len(v) for v in groups.values()) == 5


def test_success_only_for_success_outcome():
    assert RolloutResult(Outcome.SUCCESS, 1.0).success
    assert not RolloutResult(Outcome.SLIPPED, 0.0).success
