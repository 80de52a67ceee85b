"""Robot descriptions: loading, validation, the combined URDF, grasp files."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from hgrasp_torch.exceptions import AssetError, ConfigError
from hgrasp_torch.kinematics.robot import RobotDescription, robots_dir

DEFAULT = robots_dir() / "iiwa_shadow.yaml"


def _write(tmp_path: Path, data: dict, name: str = "robot.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _default_data() -> dict:
    return yaml.safe_load(DEFAULT.read_text())


def test_default_loads_and_builds_one_combined_urdf(tmp_path, monkeypatch):
    monkeypatch.setenv("HGRASP_CACHE_DIR", str(tmp_path / "cache"))
    d = RobotDescription.load("iiwa_shadow")
    assert d.has_arm and d.fixed_base
    assert d.arm is not None and len(d.arm.joints) == 7
    assert set(d.fingers) == {"thumb", "index", "middle", "ring", "little"}
    path = d.urdf_path()
    assert path.is_file() and path.parent.parent == tmp_path / "cache"
    assert d.urdf_path() == path  # cached
    root = ET.parse(path).getroot()
    links = root.findall("link")
    actuated = [j for j in root.findall("joint") if j.get("type") != "fixed"]
    assert len(links) == 40 and len(actuated) == 31
    mount = [j for j in root.findall("joint") if j.get("name") == "hgrasp_mount"]
    assert len(mount) == 1
    assert mount[0].find("parent").get("link") == "lbr_iiwa_link_7"
    assert mount[0].find("child").get("link") == "rh_forearm"
    meshes = [m.get("filename") for m in root.iter("mesh")]
    assert meshes and all(Path(m).is_absolute() and Path(m).is_file() for m in meshes)


def test_free_hand_loads(tmp_path, monkeypatch):
    monkeypatch.setenv("HGRASP_CACHE_DIR", str(tmp_path))
    d = RobotDescription.load("shadow_hand_free")
    assert not d.has_arm and not d.fixed_base and d.mount is None
    root = ET.parse(d.urdf_path()).getroot()
    assert len([j for j in root.findall("joint") if j.get("type") != "fixed"]) == 24


def test_load_by_path_and_robots_dir_override(tmp_path, monkeypatch):
    data = _default_data()
    data["name"] = "copy"
    # the copy sits elsewhere: relative grasps path now points into tmp_path
    path = _write(tmp_path, data, "copy.yaml")
    assert RobotDescription.load(path).name == "copy"
    monkeypatch.setenv("HGRASP_ROBOTS_DIR", str(tmp_path))
    assert RobotDescription.load("copy").source == path.resolve()


def test_unknown_name_is_an_asset_error():
    with pytest.raises(AssetError, match="no robot description named 'nope'"):
        RobotDescription.load("nope")


def test_missing_urdf_is_an_asset_error_naming_the_key(tmp_path):
    data = _default_data()
    data["hand"]["urdf"] = "does/not/exist.urdf"
    with pytest.raises(AssetError, match="hand.urdf"):
        RobotDescription.load(_write(tmp_path, data))
    data = _default_data()
    data["arm"]["urdf"] = "no_such_package_xyz://model.urdf"
    with pytest.raises(AssetError, match="not installed"):
        RobotDescription.load(_write(tmp_path, data))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["base"].__setitem__("position", [0.0, 0.0]), "base.position"),
        (lambda d: d["arm"].__setitem__("joints", ["lbr_iiwa_joint_1", "bogus"]), "arm.joints"),
        (lambda d: d["arm"].__setitem__("home", [0.0] * 6), "arm.home"),
        (lambda d: d["fingers"].__setitem__("sixth", {"tip": "rh_fftip", "links": []}), "sixth"),
        (lambda d: d["tool"].__setitem__("link", "rh_nowhere"), "tool.link"),
        (lambda d: d.pop("tool"), "tool"),
        (lambda d: d["hand"]["rest"].__setitem__("rh_NOPE", 0.1), "rest.rh_NOPE"),
        (lambda d: d["body_points"].__setitem__("rh_palm", [[0.0, 0.0]]), "body_points.rh_palm"),
        (lambda d: d["tool"].__setitem__("quaternion", [0, 0, 0, 0]), "tool.quaternion"),
    ],
)
def test_invalid_descriptions_raise_config_errors(tmp_path, edit, match):
    data = _default_data()
    edit(data)
    with pytest.raises(ConfigError, match=match) as info:
        RobotDescription.load(_write(tmp_path, data))
    assert str(_write(tmp_path, data)) in str(info.value) or "robot.yaml" in str(info.value)


def test_home_outside_limits_is_rejected_by_the_model(tmp_path):
    from hgrasp_torch.kinematics import RobotModel

    data = _default_data()
    data["arm"]["home"] = [0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match="arm.home"):
        RobotModel(RobotDescription.load(_write(tmp_path, data)))


def test_grasps_file_missing_then_present(tmp_path):
    data = _default_data()
    data["grasps"] = "grasps/hand.yaml"
    d = RobotDescription.load(_write(tmp_path, data))
    assert dict(d.grasps()) == {}
    with pytest.raises(ConfigError, match="does not exist yet"):
        d.grasp("precision")
    (tmp_path / "grasps").mkdir()
    (tmp_path / "grasps" / "hand.yaml").write_text(
        yaml.safe_dump({"precision": {"preshape": {"rh_FFJ3": 0.1}}, "Power": {"x": 1}})
    )
    assert d.grasp("precision")["preshape"] == {"rh_FFJ3": 0.1}
    assert d.grasp(1)["x"] == 1  # GraspType.POWER, names are case-insensitive
    with pytest.raises(ConfigError, match="medium_wrap"):
        d.grasp("medium_wrap")
    (tmp_path / "grasps" / "hand.yaml").write_text(yaml.safe_dump({"precision": [1, 2]}))
    with pytest.raises(ConfigError, match="expected a mapping"):
        d.grasps()
