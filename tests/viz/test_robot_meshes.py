"""Reading a robot's visual geometry from its URDF (hgrasp_torch.viz.robot_meshes).

The toy robot (conftest.py) has one link per kind of visual; the real one is the default
iiwa + Shadow Hand, whose hand meshes are checked against PyBullet's own reading of them.
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from hgrasp_torch.viz.robot_meshes import (
    DEFAULT_MAX_TRIANGLES,
    RobotVisuals,
    load_robot_visuals,
    visual_origin_matrix,
)

pytest.importorskip("trimesh")


def _sorted_rows(a) -> np.ndarray:
    a = np.round(np.asarray(a, float), 6)
    return a[np.lexsort(a.T[::-1])]


def _origin(xyz: str = "0 0 0", rpy: str = "0 0 0") -> np.ndarray:
    return visual_origin_matrix(ET.fromstring(f'<origin xyz="{xyz}" rpy="{rpy}"/>'))


def test_toy_robot_every_kind_of_visual(toy_robot):
    vis = load_robot_visuals(toy_robot.urdf)
    assert vis.root_link == "base"
    assert set(vis.links) == {"base", "arm", "stl", "dae", "combo"}
    assert set(vis.failures) == {"broken"} and "missing.obj" in vis.failures["broken"]
    # OBJ: the file's 8 vertices and 12 triangles, scaled, then moved by the visual origin
    toy = toy_robot
    arm = vis.links["arm"]
    assert len(arm.vertices) == len(toy.cube_v) and len(arm.triangles) == len(toy.cube_f)
    t = _origin(**toy.arm_origin)
    expected = (toy.arm_scale * toy.cube_v) @ t[:3, :3].T + t[:3, 3]
    np.testing.assert_allclose(_sorted_rows(arm.vertices), _sorted_rows(expected), atol=1e-6)
    assert arm.color == (0, 0, 255, 255) and arm.vertex_colors is None
    # STL: 4 distinct positions (the file repeats them per facet)
    np.testing.assert_allclose(_sorted_rows(vis.links["stl"].vertices), _sorted_rows(toy.tetra_v),
                               atol=1e-6)
    assert len(vis.links["stl"].triangles) == 4
    # COLLADA: the file's distinct positions, in mm scaled to m, rotated by the origin
    pos = toy.dae_positions * 0.001
    r = _origin(rpy=toy.dae_rpy)[:3, :3]
    dae = vis.links["dae"]
    assert len(dae.vertices) == len(pos) > 100
    np.testing.assert_allclose(_sorted_rows(dae.vertices), _sorted_rows(pos @ r.T), atol=2e-6)
    # a box primitive: 8 corners at the half sizes, coloured by the top-level material
    np.testing.assert_allclose(np.abs(vis.links["base"].vertices), [[0.1, 0.05, 0.025]] * 8,
                               atol=1e-7)
    assert vis.links["base"].color == (255, 0, 0, 255)
    # two visuals merged into one mesh: per-vertex colours, the sphere 0.1 above
    combo = vis.links["combo"]
    assert combo.vertex_colors is not None and len(combo.vertex_colors) == len(combo.vertices)
    green = (combo.vertex_colors[:, :3] == (0, 255, 0)).all(axis=1)
    assert green.any() and (~green).any()
    np.testing.assert_allclose(combo.vertices[green].mean(axis=0), [0, 0, 0.1], atol=2e-3)
    assert np.abs(np.linalg.norm(combo.vertices[green] - [0, 0, 0.1], axis=1) - 0.03).max() < 1e-6
    for m in vis.links.values():
        assert m.vertices.dtype == np.float32 and m.triangles.dtype == np.uint32
        assert m.triangles.max() < len(m.vertices)
        np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-5)


def test_an_unreadable_urdf_mesh_never_raises(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    (tmp_path / "r.urdf").write_text(
        '<robot name="r"><link name="a"><visual><geometry><mesh filename="bad.obj"/>'
        '</geometry></visual></link><link name="b"><visual><geometry><torus/></geometry>'
        '</visual></link></robot>')
    vis = load_robot_visuals(tmp_path / "r.urdf")
    assert vis.links == {} and set(vis.failures) == {"a", "b"}


@pytest.fixture(scope="module")
def iiwa_shadow():
    from hgrasp_torch.kinematics.robot import RobotDescription

    desc = RobotDescription.load("iiwa_shadow")
    return desc, RobotVisuals.from_description(desc), RobotVisuals.from_description(
        desc, max_triangles=0)


def test_iiwa_shadow_every_visual_is_read(iiwa_shadow):
    desc, vis, full = iiwa_shadow
    root = ET.parse(desc.urdf_path()).getroot()
    with_visual = {lk.get("name") for lk in root.findall("link") if lk.find("visual") is not None}
    assert vis.failures == {} and set(vis.links) == with_visual and len(with_visual) >= 30
    assert vis.root_link == desc.arm.base_link
    assert vis.root_position == desc.base_position
    # simplified to the budget; small meshes untouched
    assert all(len(m.triangles) <= DEFAULT_MAX_TRIANGLES for m in vis.links.values())
    assert vis.links["rh_palm"].simplified and not vis.links["rh_ffknuckle"].simplified
    assert vis.total_triangles < 0.7 * full.total_triangles
    # unsimplified: the OBJ file's distinct vertices exactly (the iiwa's visual origin is 0)
    obj = Path(full.links["lbr_iiwa_link_2"].sources[0])
    v = np.array([ln.split()[1:4] for ln in obj.read_text().splitlines()
                  if ln.startswith("v ")], float)
    np.testing.assert_allclose(_sorted_rows(full.links["lbr_iiwa_link_2"].vertices),
                               _sorted_rows(np.unique(v, axis=0)), atol=1e-6)


def test_hand_meshes_match_pybullets_reading(iiwa_shadow):
    """PyBullet's own COLLADA reader (a mesh loaded as a collision shape) gives vertices our
    link-frame mesh holds: same scale, node transforms, and no up-axis rotation (several of
    these files say Y_UP; PyBullet and we ignore it)."""
    import pybullet as p
    from scipy.spatial import cKDTree

    _, _, full = iiwa_shadow
    files = {m.sources[0]: name for name, m in full.links.items()
             if name.startswith("rh_") and m.sources[0].endswith(".dae")}
    assert len(files) >= 8
    root = ET.parse(full.urdf).getroot()
    cid = p.connect(p.DIRECT)
    try:
        with tempfile.TemporaryDirectory() as d:
            for path, link in files.items():
                vis_el = root.find(f"link[@name='{link}']/visual")
                org = vis_el.find("origin")
                scale = vis_el.find("geometry/mesh").get("scale", "1 1 1")
                u = Path(d) / f"{link}.urdf"
                u.write_text(
                    f'<robot name="t"><link name="a"><inertial><mass value="0"/><inertia '
                    f'ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial><collision>'
                    f'{ET.tostring(org, encoding="unicode") if org is not None else ""}'
                    f'<geometry><mesh filename="{path}" scale="{scale}"/></geometry>'
                    f'</collision></link></robot>')
                body = p.loadURDF(str(u), physicsClientId=cid)
                _, verts = p.getMeshData(body, -1, physicsClientId=cid)
                dist, _ = cKDTree(full.links[link].vertices).query(np.asarray(verts))
                assert len(verts) > 10 and dist.max() < 1e-4, (link, path, dist.max())
    finally:
        p.disconnect(cid)
