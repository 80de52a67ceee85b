"""A robot's visual geometry, per link, for the Rerun review (read from its URDF).

:func:`load_robot_visuals` reads every ``<visual>`` of every ``<link>`` of a URDF (the
combined iiwa + Shadow Hand URDF of :meth:`RobotDescription.urdf_path`, whose mesh paths are
absolute) and returns, per link, ONE triangle mesh in that link's frame: the URDF visual
origin and mesh scale are applied to the vertices, several visuals of a link are
concatenated, primitives (box, cylinder, sphere, capsule) are triangulated. Colours come from
the visual's URDF material (inline ``<color>`` or a top-level ``<material>`` of that name).

Mesh files are read with ``trimesh`` (OBJ and STL natively, COLLADA ``.dae`` through
``pycollada``). The COLLADA ``<up_axis>`` tag is ignored, as PyBullet ignores it: several
Shadow Hand meshes say ``Y_UP`` but are modelled in their link frame with z along the
finger, which is how PyBullet draws and collides them. Vertices are merged by position
(COLLADA files repeat a position per face corner) and vertex normals recomputed.

A link whose mesh holds more than ``max_triangles`` triangles is simplified by vertex
clustering (a grid of cubes, each cube's vertices merged into their mean), with the cube
size grown until the budget is met. A visual that cannot be read (missing file, unreadable
format, ``trimesh`` not installed) makes its link a *failure*: the logger draws the small
box it always drew for that link and warns once; nothing raises.

Example::

    vis = load_robot_visuals(RobotDescription.load("iiwa_shadow").urdf_path())
    m = vis.links["lbr_iiwa_link_1"]       # LinkMesh: vertices (N x 3), triangles (M x 3)
    vis.failures                           # {} when every visual was read
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

__all__ = ["LinkMesh", "RobotVisuals", "load_robot_visuals", "visual_origin_matrix",
           "DEFAULT_COLOR", "DEFAULT_MAX_TRIANGLES"]

#: RGBA of a visual without a material.
DEFAULT_COLOR: tuple[int, int, int, int] = (190, 190, 200, 255)

#: Triangle budget per link (more are simplified by vertex clustering).
DEFAULT_MAX_TRIANGLES = 2500


@dataclass(frozen=True)
class LinkMesh:
    """One link's visual geometry in its link frame.

    Attributes:
        link: the URDF link name.
        vertices: ``N x 3`` float32 positions (m) in the link frame.
        triangles: ``M x 3`` uint32 vertex indices.
        normals: ``N x 3`` float32 unit vertex normals.
        color: RGBA (uint8) of the whole mesh when all its visuals share one colour.
        vertex_colors: ``N x 4`` uint8 per-vertex RGBA when its visuals differ, else ``None``.
        sources: what it was built from (mesh file paths, or ``box``/``cylinder``/...).
        source_vertices: distinct vertex positions before any simplification.
        source_triangles: triangles before any simplification.
    """

    link: str
    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    color: tuple[int, int, int, int]
    vertex_colors: np.ndarray | None
    sources: tuple[str, ...]
    source_vertices: int
    source_triangles: int

    @property
    def simplified(self) -> bool:
        return len(self.triangles) < self.source_triangles


@dataclass(frozen=True)
class RobotVisuals:
    """Visual geometry of a robot's links.

    Attributes:
        links: link name -> its mesh (links without any ``<visual>`` are absent).
        failures: link name -> why one of its visuals could not be read (those links are
            drawn as boxes).
        root_link: the URDF's root link (the one no joint has as child).
        root_position: ``3`` world position of the root link's frame.
        root_quaternion: ``4`` (w, x, y, z) world orientation of the root link's frame.
        root_fixed: whether the root link stays at that pose (a fixed base); a free base
            moves, and is drawn only where a trace holds its poses.
        urdf: the URDF file it was read from.
        link_names: every link of the URDF.
    """

    links: dict[str, LinkMesh]
    failures: dict[str, str]
    root_link: str
    root_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    root_quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    root_fixed: bool = True
    urdf: str = ""
    link_names: tuple[str, ...] = field(default=())

    @classmethod
    def from_description(cls, description, *, max_triangles: int = DEFAULT_MAX_TRIANGLES
                         ) -> RobotVisuals:
        """From a :class:`~hgrasp_torch.kinematics.RobotDescription` (or its name/path):
        its combined URDF, rooted at the description's base pose."""
        from hgrasp_torch.kinematics.robot import RobotDescription

        if not isinstance(description, RobotDescription):
            description = RobotDescription.load(description)
        vis = load_robot_visuals(description.urdf_path(), max_triangles=max_triangles,
                                 root_position=description.base_position,
                                 root_quaternion=description.base_quaternion)
        return replace(vis, root_fixed=bool(description.fixed_base))

    @property
    def total_triangles(self) -> int:
        return sum(len(m.triangles) for m in self.links.values())

    @property
    def total_vertices(self) -> int:
        return sum(len(m.vertices) for m in self.links.values())


# --------------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------------


def visual_origin_matrix(origin: ET.Element | None) -> np.ndarray:
    """``4 x 4`` transform of a URDF ``<origin xyz rpy>`` (fixed-axis roll, pitch, yaw)."""
    from hgrasp_torch.kinematics.model import urdf_origin_matrix

    return urdf_origin_matrix(origin, torch.float64).numpy()


def _rgba(text: str | None) -> tuple[int, int, int, int] | None:
    if not text:
        return None
    try:
        vals = [float(v) for v in text.split()]
    except ValueError:
        return None
    if len(vals) != 4:
        return None
    return tuple(int(round(255 * min(max(v, 0.0), 1.0))) for v in vals)  # type: ignore[return-value]


def _material_color(visual: ET.Element, named: dict[str, tuple[int, int, int, int]]
                    ) -> tuple[int, int, int, int]:
    mat = visual.find("material")
    if mat is None:
        return DEFAULT_COLOR
    col = mat.find("color")
    c = _rgba(col.get("rgba")) if col is not None else None
    if c is None:
        c = named.get(mat.get("name", ""))
    return c or DEFAULT_COLOR


def _resolve_mesh_path(filename: str, urdf_dir: Path) -> Path:
    if filename.startswith("file://"):
        filename = filename[len("file://"):]
    p = Path(filename).expanduser()
    return p if p.is_absolute() else (urdf_dir / p)


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


class MeshReadError(RuntimeError):
    """A mesh file that could not be read (the message says why)."""


@lru_cache(maxsize=64)
def _read_mesh_file(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (``N x 3``, merged by position) and triangles of a mesh file, in its units."""
    if not os.path.isfile(path):
        raise MeshReadError(f"{path} does not exist")
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise MeshReadError(f"trimesh is not installed ({exc}); pip install trimesh pycollada"
                            ) from exc
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises assorted errors (and ImportError for pycollada)
        raise MeshReadError(f"{path}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshReadError(f"{path}: holds no triangles")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    return _merge_by_position(v, f)


def _merge_by_position(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uniq, inv = np.unique(v, axis=0, return_inverse=True)
    f = inv.reshape(-1)[f]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return uniq, f[keep]


def _primitive(geom: ET.Element) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    tag = geom.tag
    if tag == "box":
        size = [float(s) for s in geom.get("size", "0 0 0").split()]
        m = trimesh.creation.box(extents=size)
    elif tag == "cylinder":
        m = trimesh.creation.cylinder(radius=float(geom.get("radius", 0)),
                                      height=float(geom.get("length", 0)), sections=24)
    elif tag == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=float(geom.get("radius", 0)))
    elif tag == "capsule":
        m = trimesh.creation.capsule(height=float(geom.get("length", 0)),
                                     radius=float(geom.get("radius", 0)), count=[12, 12])
    else:
        raise MeshReadError(f"unsupported URDF geometry <{tag}>")
    return _merge_by_position(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), np.array([0.0, 0.0, 1.0]))


def _cluster(v: np.ndarray, f: np.ndarray, cell: float, extra: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    keys = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    nv = np.zeros((len(counts), 3))
    np.add.at(nv, inv, v)
    nv /= counts[:, None]
    nf = inv[f]
    keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[keep]
    _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(first)]
    ne = None
    if extra is not None:
        ne = np.zeros((len(counts), extra.shape[1]), dtype=extra.dtype)
        ne[inv] = extra  # any member's value
    return nv, nf, ne


def _simplify(v: np.ndarray, f: np.ndarray, max_triangles: int, extra: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if max_triangles <= 0 or len(f) <= max_triangles:
        return v, f, extra
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) or 1.0
    cell = diag / 400.0
    out = (v, f, extra)
    for _ in range(40):
        out = _cluster(v, f, cell, extra)
        if len(out[1]) <= max_triangles:
            break
        cell *= 1.25
    return out


def load_robot_visuals(urdf: str | os.PathLike[str], *,
                       max_triangles: int = DEFAULT_MAX_TRIANGLES,
                       root_position=(0.0, 0.0, 0.0),
                       root_quaternion=(1.0, 0.0, 0.0, 0.0)) -> RobotVisuals:
    """Reads the visual geometry of every link of ``urdf`` (see the module docstring).

    Never raises for a bad visual: its link goes to :attr:`RobotVisuals.failures`. Raises
    only if ``urdf`` itself cannot be parsed (the caller falls back to boxes then).
    """
    urdf = Path(urdf)
    root = ET.parse(urdf).getroot()
    named = {m.get("name", ""): c for m in root.findall("material")
             if (c := _rgba(m.find("color").get("rgba") if m.find("color") is not None
                            else None)) is not None}
    child_links = {j.find("child").get("link") for j in root.findall("joint")
                   if j.find("child") is not None}
    link_names = tuple(lk.get("name", "") for lk in root.findall("link"))
    roots = [n for n in link_names if n not in child_links]
    links: dict[str, LinkMesh] = {}
    failures: dict[str, str] = {}
    for lk in root.findall("link"):
        name = lk.get("name", "")
        visuals = lk.findall("visual")
        if not visuals:
            continue
        vs, fs, cols, sources = [], [], [], []
        n_off = 0
        try:
            for vis in visuals:
                geom_el = vis.find("geometry")
                if geom_el is None or len(geom_el) == 0:
                    raise MeshReadError("a <visual> without <geometry>")
                geom = geom_el[0]
                if geom.tag == "mesh":
                    path = _resolve_mesh_path(geom.get("filename", ""), urdf.parent)
                    v, f = _read_mesh_file(str(path))
                    scale = np.array([float(s) for s in geom.get("scale", "1 1 1").split()])
                    if scale.size == 1:
                        scale = np.repeat(scale, 3)
                    v = v * scale
                    if np.prod(scale) < 0:  # a mirroring scale flips the winding
                        f = f[:, [0, 2, 1]]
                    sources.append(str(path))
                else:
                    v, f = _primitive(geom)
                    sources.append(geom.tag)
                t = visual_origin_matrix(vis.find("origin"))
                v = v @ t[:3, :3].T + t[:3, 3]
                vs.append(v)
                fs.append(f + n_off)
                n_off += len(v)
                cols.append(np.tile(np.array(_material_color(vis, named), np.uint8),
                                    (len(v), 1)))
        except Exception as exc:  # a bad visual never stops a run: box for this link
            failures[name] = str(exc)
            continue
        v = np.concatenate(vs)
        f = np.concatenate(fs)
        c = np.concatenate(cols)
        n_src_v, n_src_f = len(v), len(f)
        uniform = bool((c == c[0]).all())
        v, f, c2 = _simplify(v, f, max_triangles, None if uniform else c)
        links[name] = LinkMesh(
            link=name, vertices=v.astype(np.float32), triangles=f.astype(np.uint32),
            normals=_vertex_normals(v, f).astype(np.float32),
            color=tuple(int(x) for x in c[0]),  # type: ignore[arg-type]
            vertex_colors=None if uniform else c2, sources=tuple(sources),
            source_vertices=n_src_v, source_triangles=n_src_f)
    return RobotVisuals(
        links=links, failures=failures, root_link=roots[0] if roots else "",
        root_position=tuple(float(x) for x in root_position),  # type: ignore[arg-type]
        root_quaternion=tuple(float(x) for x in root_quaternion),  # type: ignore[arg-type]
        urdf=str(urdf), link_names=link_names)
