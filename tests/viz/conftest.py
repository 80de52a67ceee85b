"""A toy robot URDF for the robot-mesh tests: one link per kind of visual.

=========  =============================================================================
link       visual
=========  =============================================================================
base       the root link: a box, coloured by a top-level ``<material name="Red">``
arm        ``cube.obj`` (8 vertices, 12 triangles), scale 2, origin xyz + rpy, inline colour
stl        ``tetra.stl`` (ASCII, 4 vertices, 4 triangles)
dae        the Shadow Hand's ``f_knuckle_E3M5.dae`` (deformable-gym), scale 0.001, rpy
combo      two visuals of different colours: a cylinder and a sphere above it
broken     a mesh file that does not exist (drawn as a box, warned once)
tip        no visual at all (nothing drawn)
=========  =============================================================================
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

CUBE_V = np.array([[x, y, z] for x in (0.0, 0.1) for y in (0.0, 0.1) for z in (0.0, 0.1)])
CUBE_F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                   [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
TETRA_V = np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
ARM_ORIGIN = {"xyz": "0.1 0 0.2", "rpy": "0.3 -0.2 1.0"}
ARM_SCALE = 2.0
DAE_RPY = "1.5707963 0 0"


@dataclass(frozen=True)
class ToyRobot:
    """The toy URDF, its files, and what they hold (for the expected values)."""

    urdf: Path
    obj: Path
    stl: Path
    dae: Path
    links: tuple[str, ...]
    arm_origin: dict
    dae_positions: np.ndarray
    cube_v: np.ndarray = field(default_factory=lambda: CUBE_V)
    cube_f: np.ndarray = field(default_factory=lambda: CUBE_F)
    tetra_v: np.ndarray = field(default_factory=lambda: TETRA_V)
    arm_scale: float = ARM_SCALE
    dae_rpy: str = DAE_RPY


def knuckle_dae() -> Path:
    from hgrasp_torch.kinematics.robot import resolve_asset

    return resolve_asset("deformable_gym://assets/meshes/components/f_knuckle/f_knuckle_E3M5.dae",
                         Path("."), key="test", source="test")


def dae_positions(path: Path) -> np.ndarray:
    """The distinct vertex positions of a COLLADA file, read with ElementTree (not trimesh)."""
    ns = {"c": "http://www.collada.org/2005/11/COLLADASchema"}
    root = ET.parse(path).getroot()
    sources = {s.get("id"): s for s in root.iterfind(".//c:source", ns)}
    out = []
    for inp in root.iterfind(".//c:vertices/c:input[@semantic='POSITION']", ns):
        fa = sources[inp.get("source").lstrip("#")].find("c:float_array", ns)
        out.append(np.array(fa.text.split(), float).reshape(-1, 3))
    return np.unique(np.concatenate(out), axis=0)


def _write_files(d: Path) -> tuple[Path, Path]:
    obj = d / "cube.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_V)
                   + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in CUBE_F))
    stl = d / "tetra.stl"
    lines = ["solid tetra"]
    for tri in TETRA_F:
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {x} {y} {z}" for x, y, z in TETRA_V[tri]]
        lines += [" endloop", "endfacet"]
    stl.write_text("\n".join(lines + ["endsolid tetra", ""]))
    return obj, stl


@pytest.fixture
def toy_robot(tmp_path) -> ToyRobot:
    obj, stl = _write_files(tmp_path)
    dae = knuckle_dae()
    o = ARM_ORIGIN
    urdf = f"""<robot name="toy">
  <material name="Red"><color rgba="1 0 0 1"/></material>
  <link name="base"><visual><geometry><box size="0.2 0.1 0.05"/></geometry>
    <material name="Red"/></visual></link>
  <link name="arm"><visual><origin xyz="{o['xyz']}" rpy="{o['rpy']}"/>
    <geometry><mesh filename="cube.obj" scale="{ARM_SCALE} {ARM_SCALE} {ARM_SCALE}"/></geometry>
    <material name="arm_mat"><color rgba="0 0 1 1"/></material></visual></link>
  <link name="stl"><visual><geometry><mesh filename="{stl}"/></geometry></visual></link>
  <link name="dae"><visual><origin rpy="{DAE_RPY}"/>
    <geometry><mesh filename="{dae}" scale="0.001 0.001 0.001"/></geometry></visual></link>
  <link name="combo">
    <visual><geometry><cylinder radius="0.02" length="0.1"/></geometry>
      <material name="b"><color rgba="0 0 1 1"/></material></visual>
    <visual><origin xyz="0 0 0.1"/><geometry><sphere radius="0.03"/></geometry>
      <material name="g"><color rgba="0 1 0 1"/></material></visual>
  </link>
  <link name="broken"><visual><geometry><mesh filename="missing.obj"/></geometry></visual></link>
  <link name="tip"/>
"""
    chain = ["base", "arm", "stl", "dae", "combo", "broken", "tip"]
    for a, b in zip(chain, chain[1:], strict=False):
        urdf += (f'  <joint name="j_{b}" type="revolute"><parent link="{a}"/>'
                 f'<child link="{b}"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>'
                 f'<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>\n')
    path = tmp_path / "toy.urdf"
    path.write_text(urdf + "</robot>\n")
    return ToyRobot(path, obj, stl, dae, tuple(chain), arm_origin=dict(ARM_ORIGIN),
                    dae_positions=dae_positions(dae))
