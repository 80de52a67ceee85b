"""Graspable objects: primitives, URDF and mesh files, the training and transfer sets.

An :class:`ObjectSpec` says what to load (a primitive, a URDF or a mesh), its mass and
friction, and optionally a static three-post pedestal under it. The six training objects
(paper Fig. 3) are designed so that each is grasped by its own grasp type only, at the one
physics setting of :class:`~hgrasp_torch.sim.config.PhysicsConfig`:

========  ==========================================  =====================================
name      object                                       why only its own type holds it
========  ==========================================  =====================================
P1, P2    standing cylinders r 1.25 cm, h 4 / 5 cm,   too short for the side wrap (the palm
          40 / 50 g, mu 1.0                            would hit the table); power's palm
                                                       presses them without wrapping
M1, M2    standing cylinders r 1.5 cm, h 12 / 15 cm,  heavy and slippery: a pinch cannot
          700 / 800 g, mu 0.5                          hold them; too thin for the power
                                                       wrap, which tips them over
W1, W2    spheres r 3.5 / 3.75 cm, 650 g, mu 0.8, on  the power wrap cages them below the
          a static three-post pedestal (posts r 4 mm,  equator; a pinch or a side wrap holds
          4 cm tall, on a 2.2 cm ring)                 only by friction and lets them slip
========  ==========================================  =====================================

Friction values are the object's; Bullet multiplies them with the hand's and the table's
(both 1.0), so an object's friction acts against hand and table alike.

The ten transfer objects (paper Table 1) are different shapes and sizes: boxes, cylinders,
spheres, a flat box and two ``pybullet_data`` meshes (duck, mug).

The wider unseen set ``unseen_wide`` (:data:`UNSEEN_WIDE_OBJECTS`, names ``U_*``) adds
sixteen objects of other shapes, sizes, masses and frictions: boxes standing and lying, a
lying cylinder, tall boxes and rods, a wide jar, heavier and lighter balls, and
``pybullet_data`` toys (domino, Lego brick, Stanford bunny at two scales). Each is one that
the Shadow Hand can hold with one of the three grasp types, :data:`UNSEEN_WIDE_TYPES` says
which: precision for small objects (a fingertip pinch from above fits them and the palm
stays clear of the table), medium wrap for long or tall ones (the side wrap holds the palm
9 cm above the table, so it needs an object that reaches up to the fingers), power for
balls on the pedestal and for bulky objects whose top the palm can cover. As for every
unseen object, the objects' own ``grasp_type`` is ``None``. Sizes are extents in cm (box
x y z, cylinder diameter x height), masses in g; the last column is the stated type's
scripted success (the demonstrations' rule with its natural variation) on ten random
placements, as ``experiments/exclusivity_matrix.py --trials 10 --types TYPE --objects
NAME`` measures it, with "(n u.)" when n of the failures were ``unreachable`` (the rule
snaps its finger direction to a box face, which can point where the arm cannot reach):

==============  ==================================  ==========  ===================  =====
name            object                              type        why                  rule
==============  ==================================  ==========  ===================  =====
U_box_standing  box 2.2 x 2.8 x 5.4, 60, mu 0.9     precision   small, narrow faces  6/10
                (standing on its small face)                    fit the pinch        (4 u.)
U_box_lying     box 3.6 x 2.4 x 2.8, 50, mu 1.0     precision   low and small: a     7/10
                (lying: long axis horizontal)                   pinch across a face  (2 u.)
U_cyl_lying     cylinder 2.6 x 3 lying, 30, mu 1.2  precision   too low for a wrap;  5/10
                                                                pinched across
U_cyl_dense     cylinder 2.6 x 4.5, 120, mu 1.0     precision   about P1's size,     10/10
                                                                2.5 times as dense
U_domino        domino mesh at 1.3: 3.8 x 1.3 x     precision   thin: the pinch      9/10
                7.2 (on its edge), 40, mu 0.8                   closes across it
U_lego          Lego brick (box collision           precision   small brick          4/10
                3.2 x 3.2 x 2.3), 30, mu 0.9
U_box_tall      box 3 x 3 x 14, 500, mu 0.6         medium      tall and heavy:      6/10
                                                    wrap        fingers wrap around  (4 u.)
U_rod_thin      cylinder 2.4 x 14, 250, mu 0.5      medium      long and slippery    10/10
                                                    wrap
U_rod_long      cylinder 2.6 x 16, 400, mu 0.7      medium      long                 10/10
                                                    wrap
U_can           cylinder 5.6 x 7, 200, mu 0.8       medium      wide: only a wrap    9/10
                                                    wrap        spans it
U_bunny         bunny mesh, scale 0.035             medium      upright, 7 cm tall;  9/10
                (3.6 x 5.5 x 7.3), 80, mu 0.9       wrap        the wrap encloses it
U_ball_heavy    sphere d 7.8 on the pedestal,       power       heavy ball: caged    7/10
                800, mu 1.0                                     below its equator
U_ball_small    sphere d 6.8 on the pedestal,       power       ball                 10/10
                500, mu 0.9
U_ball_light    sphere d 7.4 on the pedestal,       power       light ball           7/10
                250, mu 0.8
U_jar           cylinder 7 x 9, 150, mu 1.0         power       too wide for the     10/10
                                                                pinch and the wrap
U_bunny_big     bunny mesh, scale 0.05              power       bulky and heavy:     7/10
                (5 x 7.6 x 10.3), 400, mu 1.0                   the palm covers it
==============  ==================================  ==========  ===================  =====

The stated type is not always the only one that holds an object. On five placements each
(ten for U_bunny_big by precision), the other types held U_rod_long by power 5/5 and by
precision 3/5, U_bunny by precision 4/5, U_domino by medium wrap 4/5 and by power 2/5,
U_box_standing and U_ball_small by medium wrap 3/5, U_box_tall by power 3/5, U_cyl_dense
by power 2/5, and U_bunny_big by precision 5/10 and by medium wrap 2/5; every other pair at
most 1/5. The mesh objects collide with their convex hulls, close to what the camera sees;
only the balls rest on a pedestal. The lying cylinder has a little rolling friction
(:attr:`ObjectSpec.rolling_friction`): without it, Bullet's contacts on its curved side
roll it away from rest by about a centimetre a second.

The soft object ``deformable`` (:data:`DEFORMABLE_OBJECT`, paper Sec. 4.3 and Fig. 9: a
slippery plastic bag of cables) is a tetrahedral soft body: deformable-gym's
``pillow_small.vtk`` (131 nodes, 329 tetrahedra) scaled to 12 x 8 x 5 cm, 100 g, friction
0.5 (the low end of the rigid objects' 0.5-1.2; Bullet multiplies it with the hand's 1.0),
simulated as a NeoHookean solid (:class:`SoftBodySpec`) in PyBullet's deformable world
(:class:`~hgrasp_torch.sim.scene.Scene` builds that world only for a soft object). It is
not in any learning set: name it (``env.objects: [deformable]``). The recipes' pinch
(thumb against index and middle, about 5.6 cm apart when open) cannot span the bag's
8 cm width: closed on its top skin it slips out as the hand lifts; lowered 2-3 cm, around
its centre, the fingertips sink in and squeeze it, and it holds through the shake
(``tests/sim/test_rollout.py``; the failure the paper's Fig. 10 shows on the real bag).
The power grasp presses the bag flat against the table and never lifts it.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import AssetError, ConfigError

#: Mesh formats whose contents :func:`check_mesh_file` reads (others: present, non-empty).
_PARSED_MESHES = (".obj",)


def check_mesh_file(path: str | Path) -> None:
    """Checks that a mesh file can give a body a shape, before anything is simulated.

    An ``.obj`` must hold at least four vertices, all finite, not all in one plane, and at
    least one face whose indices name them (PyBullet turns a file without them into an
    empty or degenerate shape that falls through the table or cannot be touched, which a
    learning run would read as a failed grasp). Other formats (``.stl``, ``.dae``) must be
    present and non-empty.

    Raises:
        AssetError: it is not.
    """
    p = Path(path)
    if not p.is_file():
        raise AssetError(f"mesh {p} does not exist")
    if p.suffix.lower() not in _PARSED_MESHES:
        if p.stat().st_size == 0:
            raise AssetError(f"mesh {p} is empty")
        return
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    try:
        text = p.read_text(errors="strict")
    except (UnicodeDecodeError, OSError) as exc:
        raise AssetError(f"mesh {p} is not a readable Wavefront OBJ file ({exc})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("a vertex needs three coordinates")
            elif parts[0] == "f":
                faces.append([int(x.split("/")[0]) for x in parts[1:]])
        except ValueError as exc:
            raise AssetError(f"mesh {p}, line {lineno}: not Wavefront OBJ ({exc})") from None
    v = np.asarray(verts, dtype=float).reshape(-1, 3)
    if len(v) < 4 or not faces:
        raise AssetError(f"mesh {p} holds {len(v)} vertices and {len(faces)} faces; a solid "
                         "needs at least four vertices and one face")
    if not np.isfinite(v).all():
        raise AssetError(f"mesh {p} has non-finite vertex coordinates")
    n = len(v)
    for f in faces:
        if len(f) < 3 or any(not (1 <= i <= n or -n <= i <= -1) for i in f):
            raise AssetError(f"mesh {p} has a face {f} whose vertex indices are not those of "
                             f"its {n} vertices")
    spread = np.linalg.svd(v - v.mean(0), compute_uv=False)
    if spread[2] <= 1e-9 * max(spread[0], 1e-12):
        raise AssetError(f"mesh {p} is flat (all vertices in one plane): it has no volume")


def check_urdf_file(path: str | Path) -> None:
    """Checks that a URDF file describes a body, before anything is simulated: XML whose
    root is ``<robot>`` with at least one ``<link>``, every mesh it names present (relative
    to the URDF's folder, or absolute; ``package://`` names are left to PyBullet) and, for
    ``.obj`` meshes, a solid (:func:`check_mesh_file`).

    Raises:
        AssetError: it does not.
    """
    import xml.etree.ElementTree as ET

    p = Path(path)
    try:
        root = ET.parse(p).getroot()
    except (ET.ParseError, OSError) as exc:
        raise AssetError(f"URDF {p} is not readable XML ({exc})") from None
    if root.tag != "robot":
        raise AssetError(f"URDF {p}: the root element is <{root.tag}>, not <robot>")
    if root.find("link") is None:
        raise AssetError(f"URDF {p} has no <link>: there is no body to load")
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if not name or name.startswith("package://"):
            continue
        mp = Path(name) if Path(name).is_absolute() else p.parent / name
        if not mp.is_file():
            raise AssetError(f"URDF {p} names the mesh {name!r}, which does not exist "
                             f"({mp})")
        check_mesh_file(mp)

__all__ = [
    "ObjectSpec",
    "PedestalSpec",
    "SoftBodySpec",
    "DEFORMABLE_OBJECT",
    "scaled_vtk",
    "read_vtk_points",
    "TRAINING_OBJECTS",
    "TRANSFER_OBJECTS",
    "UNSEEN_WIDE_OBJECTS",
    "UNSEEN_WIDE_TYPES",
    "ALL_OBJECTS",
    "training_objects",
    "get_object",
]

_SHAPES = ("box", "cylinder", "sphere", "capsule", "urdf", "mesh", "soft")

_SOFT_MODELS = ("neo_hookean", "mass_spring")


@dataclass(frozen=True)
class SoftBodySpec:
    """How PyBullet simulates a soft object (``p.loadSoftBody``'s parameters).

    The defaults are deformable-gym's pillow material (Young's modulus 10 kPa, Poisson's
    ratio 0.2: ``mu = E / (2 (1 + nu))``, ``lambda = E nu / ((1 + nu) (1 - 2 nu))``, damping
    0.005, a 0.5 mm margin) at a 1/960 s step: the bag settles on the table (it sags about
    a tenth) and then stays put, and stays stable through whole rollouts
    (``tests/sim/test_scene.py``, ``tests/sim/test_rollout.py``).

    Attributes:
        model: ``neo_hookean`` (a tetrahedral NeoHookean solid) or ``mass_spring`` (springs
            along the mesh's edges).
        neo_hookean_mu: NeoHookean shear modulus (Pa).
        neo_hookean_lambda: NeoHookean first Lame parameter (Pa).
        damping: NeoHookean damping, or the springs' damping stiffness.
        spring_stiffness: the springs' elastic stiffness (``mass_spring``).
        bending_stiffness: the bending springs' stiffness (``mass_spring``; 0: none).
        collision_margin: contact margin of the nodes and faces (m).
        self_collision: let the body collide with itself.
        face_contact: contacts on faces as well as nodes (slower; finer).
        time_step: the physics step (s) of a scene with this body, in place of
            ``PhysicsConfig.time_step``: at the rigid objects' 1/480 s the fingertips'
            contacts with the 131-node body are too coarse for a pinch that squeezes it to
            hold it (it slips out in the lift, or the body blows up); at 1/960 s it holds.
    """

    model: str = "neo_hookean"
    neo_hookean_mu: float = 4167.0
    neo_hookean_lambda: float = 2778.0
    damping: float = 0.005
    spring_stiffness: float = 100.0
    bending_stiffness: float = 0.0
    collision_margin: float = 0.0005
    self_collision: bool = False
    face_contact: bool = False
    time_step: float = 1.0 / 960.0

    def __post_init__(self) -> None:
        if self.model not in _SOFT_MODELS:
            raise ConfigError(f"soft body model must be one of {_SOFT_MODELS}, got "
                              f"{self.model!r}")
        for n in ("neo_hookean_mu", "neo_hookean_lambda", "spring_stiffness",
                  "collision_margin", "time_step"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"soft body {n} must be a finite number > 0, got {v!r}")
        for n in ("damping", "bending_stiffness"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"soft body {n} must be a finite number >= 0, got {v!r}")

    def load_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``p.loadSoftBody`` for this model."""
        kw: dict[str, Any] = {"collisionMargin": float(self.collision_margin),
                              "useSelfCollision": int(self.self_collision),
                              "useFaceContact": int(self.face_contact)}
        if self.model == "neo_hookean":
            kw.update(useNeoHookean=1, NeoHookeanMu=float(self.neo_hookean_mu),
                      NeoHookeanLambda=float(self.neo_hookean_lambda),
                      NeoHookeanDamping=float(self.damping))
        else:
            kw.update(useMassSpring=1, springElasticStiffness=float(self.spring_stiffness),
                      springDampingStiffness=float(self.damping),
                      useBendingSprings=int(self.bending_stiffness > 0),
                      springBendingStiffness=float(self.bending_stiffness))
        return kw


def read_vtk_points(path: str | Path) -> np.ndarray:
    """The node positions (``n x 3``) of a legacy ASCII VTK unstructured grid.

    Raises:
        AssetError: the file is not one (no ``POINTS`` section with ``n`` finite points).
    """
    lines, start, n = _vtk_lines(path)
    try:
        pts = np.array([[float(x) for x in lines[i].split()[:3]]
                        for i in range(start, start + n)], dtype=np.float64)
    except (ValueError, IndexError) as exc:
        raise AssetError(f"VTK file {path}: unreadable POINTS ({exc})") from None
    if pts.shape != (n, 3) or not np.isfinite(pts).all() or n < 4:
        raise AssetError(f"VTK file {path}: needs at least four finite 3-D points")
    return pts


def _vtk_lines(path: str | Path) -> tuple[list[str], int, int]:
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise AssetError(f"VTK file {p} is not readable ({exc})") from None
    for i, line in enumerate(lines):
        parts = line.split()
        if parts and parts[0] == "POINTS":
            try:
                n = int(parts[1])
            except (IndexError, ValueError):
                break
            # one point a line (the files PyBullet and Gmsh write)
            return lines, i + 1, n
    raise AssetError(f"VTK file {p} has no POINTS section: not a legacy VTK mesh")


def scaled_vtk(path: str | Path, half_extents: tuple[float, float, float]) -> Path:
    """A copy of the VTK mesh at ``path`` whose nodes fill the box ``+-half_extents``
    (centred on the origin; ``p.loadSoftBody`` scales uniformly only). Written once into
    the temporary directory, named by a hash of the source and the size (atomic: parallel
    processes may write it at the same time).

    Raises:
        AssetError: the file is not a legacy VTK mesh.
    """
    src = Path(path)
    lines, start, n = _vtk_lines(src)
    pts = read_vtk_points(src)
    lo, hi = pts.min(0), pts.max(0)
    ext = np.maximum(hi - lo, 1e-12)
    q = (pts - (lo + hi) / 2) / ext * 2 * np.asarray(half_extents, dtype=np.float64)
    body = "\n".join(lines[:start] + [" ".join(f"{v:.9g}" for v in r) for r in q]
                      + lines[start + n:]) + "\n"
    key = hashlib.sha1(body.encode()).hexdigest()[:16]
    out_dir = Path(tempfile.gettempdir()) / "hgrasp_soft_meshes"
    out = out_dir / f"{src.stem}_{key}.vtk"
    if not out.is_file():
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / f".{out.name}.{os.getpid()}"
        tmp.write_text(body)
        os.replace(tmp, out)
    return out


@dataclass(frozen=True)
class PedestalSpec:
    """A static three-post pedestal an object rests on (posts on a ring around its centre).

    Attributes:
        post_radius: radius of each post (m).
        post_height: height of each post (m).
        ring_radius: distance of the posts' axes from the object's centre (m).
    """

    post_radius: float = 0.004
    post_height: float = 0.04
    ring_radius: float = 0.022


@dataclass(frozen=True)
class ObjectSpec:
    """What to load as the object of a trial.

    Attributes:
        name: unique name.
        shape: ``box``, ``cylinder``, ``sphere``, ``capsule``, ``urdf``, ``mesh`` or
            ``soft`` (a soft body from a tetrahedral ``.vtk`` mesh).
        size: primitive dimensions: box ``(hx, hy, hz)`` half extents; cylinder and capsule
            ``(radius, height)`` (capsule height between the hemisphere centres); sphere
            ``(radius,)``; empty for files; a soft body ``(hx, hy, hz)``: the half extents
            its mesh is scaled to at rest (:func:`scaled_vtk`).
        mass: kg (a URDF's own masses are kept when ``None``).
        friction: lateral friction (``None`` keeps a URDF's own).
        spinning_friction: spinning friction.
        path: URDF or mesh file for ``urdf`` / ``mesh`` shapes.
        scale: uniform scale of a file's geometry.
        pedestal: a static pedestal under the object, or ``None``.
        lying: a cylinder or capsule lies on its side (axis along the object's x) instead of
            standing.
        grasp_type: the type the object is designed for (training objects), else ``None``.
        color: RGBA used in GUI and camera images.
        rolling_friction: rolling friction (Bullet's rolling resistance, m): 0 for most
            objects; a lying cylinder needs a little, else Bullet's contacts on its curved
            side roll it away from rest.
        soft: a soft body's simulation parameters (``soft`` shape only; its default
            :class:`SoftBodySpec` when ``None``).
    """

    name: str
    shape: str
    size: tuple[float, ...] = ()
    mass: float | None = 0.1
    friction: float | None = 1.0
    spinning_friction: float = 0.005
    path: Path | None = None
    scale: float = 1.0
    pedestal: PedestalSpec | None = None
    lying: bool = False
    grasp_type: GraspType | None = None
    color: tuple[float, float, float, float] = (0.85, 0.45, 0.2, 1.0)
    rolling_friction: float = 0.0
    soft: SoftBodySpec | None = None

    def __post_init__(self) -> None:
        if self.shape not in _SHAPES:
            raise ConfigError(
                f"object {self.name!r}: shape must be one of {_SHAPES}, got {self.shape!r}"
            )
        need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}
        if self.shape == "soft":
            if len(self.size) != 3 or not all(math.isfinite(s) and s > 0 for s in self.size):
                raise ConfigError(f"object {self.name!r}: a soft body needs 3 positive half "
                                  f"extents, got {self.size!r}")
            if self.soft is None:
                object.__setattr__(self, "soft", SoftBodySpec())
            if self.pedestal is not None or self.lying:
                raise ConfigError(f"object {self.name!r}: a soft body rests on the table "
                                  "(no pedestal, not lying)")
            if self.mass is None or self.friction is None:
                raise ConfigError(f"object {self.name!r}: a soft body needs a mass and a "
                                  "friction")
        elif self.soft is not None:
            raise ConfigError(f"object {self.name!r}: soft body parameters need the 'soft' "
                              f"shape, not {self.shape!r}")
        if self.shape in need:
            if len(self.size) != need[self.shape] or not all(
                math.isfinite(s) and s > 0 for s in self.size
            ):
                raise ConfigError(
                    f"object {self.name!r}: a {self.shape} needs {need[self.shape]} positive "
                    f"sizes, got {self.size!r}"
                )
        else:
            if self.path is None:
                raise ConfigError(f"object {self.name!r}: shape {self.shape!r} needs a path")
            if not Path(self.path).is_file():
                raise AssetError(
                    f"object {self.name!r}: {self.shape} file {self.path} does not exist; give "
                    f"an existing file"
                )
        if self.mass is not None and not (math.isfinite(self.mass) and self.mass > 0):
            raise ConfigError(f"object {self.name!r}: mass must be > 0, got {self.mass}")
        if self.friction is not None and not (math.isfinite(self.friction) and self.friction >= 0):
            raise ConfigError(f"object {self.name!r}: friction must be >= 0, got {self.friction}")
        if not (math.isfinite(self.rolling_friction) and self.rolling_friction >= 0):
            raise ConfigError(f"object {self.name!r}: rolling friction must be >= 0, got "
                              f"{self.rolling_friction}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"object {self.name!r}: scale must be > 0, got {self.scale}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        name: str | None = None,
        *,
        scale: float = 1.0,
        mass: float | None = None,
        friction: float | None = None,
        **kwargs: Any,
    ) -> ObjectSpec:
        """An object loaded from a URDF file (its own masses and friction unless given).

        Raises:
            AssetError: the file does not exist, is not a URDF with at least one link, or
                names a mesh that does not exist or holds no solid (:func:`check_urdf_file`).
        """
        p = Path(path).expanduser()
        if not p.is_file():
            raise AssetError(f"object URDF {p} does not exist; give an existing .urdf file")
        check_urdf_file(p)
        return cls(name or p.stem, "urdf", (), mass, friction, path=p.resolve(), scale=scale,
                   **kwargs)

    @classmethod
    def from_mesh(
        cls,
        path: str | Path,
        mass: float,
        name: str | None = None,
        *,
        scale: float = 1.0,
        friction: float = 1.0,
        **kwargs: Any,
    ) -> ObjectSpec:
        """An object whose visual and collision shape is a mesh file (``.obj``; PyBullet uses
        its convex hull for collisions of a moving body).

        Raises:
            AssetError: the file does not exist or holds no solid (:func:`check_mesh_file`).
        """
        p = Path(path).expanduser()
        if not p.is_file():
            raise AssetError(f"object mesh {p} does not exist; give an existing .obj file")
        check_mesh_file(p)
        return cls(name or p.stem, "mesh", (), mass, friction, path=p.resolve(), scale=scale,
                   **kwargs)

    def with_(self, **changes: Any) -> ObjectSpec:
        """A copy with some fields changed."""
        return replace(self, **changes)

    # ------------------------------------------------------------------ geometry
    @property
    def is_primitive(self) -> bool:
        return self.shape in ("box", "cylinder", "sphere", "capsule")

    @property
    def is_soft(self) -> bool:
        """A soft body (simulated in PyBullet's deformable world)."""
        return self.shape == "soft"

    def local_half_extents(self) -> np.ndarray:
        """``3`` half extents of the object's axis-aligned box in its own frame (primitives)."""
        s = self.size
        if self.shape in ("box", "soft"):  # a soft body: its box at rest
            he = np.array(s)
        elif self.shape == "sphere":
            he = np.full(3, s[0])
        elif self.shape == "cylinder":
            he = np.array([s[0], s[0], s[1] / 2])
        elif self.shape == "capsule":
            he = np.array([s[0], s[0], s[1] / 2 + s[0]])
        else:
            raise ConfigError(f"object {self.name!r}: half extents are known for primitives "
                              "and soft bodies only")
        if self.lying:
            he = he[[2, 1, 0]]
        return he

    def signed_distance(self, points_local: np.ndarray) -> np.ndarray:
        """Signed distance of points (object frame) to the primitive (negative inside); for
        a soft body, to its box at rest.

        Args:
            points_local: ``n x 3`` points in the object's frame (centre of the primitive).

        Returns:
            ``n`` signed distances (m).
        """
        p = np.asarray(points_local, dtype=np.float64).reshape(-1, 3)
        if self.lying:  # rotate the lying axis (x) back onto z
            p = p[:, [2, 1, 0]]
        s = self.size
        if self.shape == "sphere":
            return np.linalg.norm(p, axis=1) - s[0]
        if self.shape in ("box", "soft"):
            q = np.abs(p) - np.array(s)
            return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        if self.shape == "cylinder":
            r, h = s
            d = np.stack([np.linalg.norm(p[:, :2], axis=1) - r, np.abs(p[:, 2]) - h / 2], 1)
            return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)
        if self.shape == "capsule":
            r, h = s
            z = np.clip(p[:, 2], -h / 2, h / 2)
            seg = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)
            return np.linalg.norm(p - seg, axis=1) - r
        raise ConfigError(f"object {self.name!r}: distances are known for primitives only")

    def surface_distance(self, points_local: np.ndarray) -> np.ndarray:
        """Unsigned distance of points (object frame) to the primitive's surface: ``n``."""
        return np.abs(self.signed_distance(points_local))


def _pb_data(rel: str) -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / rel


_PED = PedestalSpec()
_P, _M, _W = GraspType.PRECISION, GraspType.MEDIUM_WRAP, GraspType.POWER

#: The six training objects, two per grasp type (paper Fig. 3); see the module docstring.
TRAINING_OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("P1", "cylinder", (0.0125, 0.04), 0.04, 1.0, grasp_type=_P,
               color=(0.9, 0.3, 0.3, 1)),
    ObjectSpec("P2", "cylinder", (0.0125, 0.05), 0.05, 1.0, grasp_type=_P,
               color=(0.9, 0.5, 0.3, 1)),
    ObjectSpec("M1", "cylinder", (0.015, 0.12), 0.7, 0.5, grasp_type=_M, color=(0.3, 0.6, 0.9, 1)),
    ObjectSpec("M2", "cylinder", (0.015, 0.15), 0.8, 0.5, grasp_type=_M, color=(0.3, 0.4, 0.9, 1)),
    ObjectSpec("W1", "sphere", (0.035,), 0.65, 0.8, pedestal=_PED, grasp_type=_W,
               color=(0.3, 0.8, 0.4, 1)),
    ObjectSpec("W2", "sphere", (0.0375,), 0.65, 0.8, pedestal=_PED, grasp_type=_W,
               color=(0.2, 0.7, 0.5, 1)),
)


def _transfer() -> tuple[ObjectSpec, ...]:
    gray = (0.6, 0.6, 0.65, 1.0)
    objs = [
        ObjectSpec("T_box_small", "box", (0.012, 0.012, 0.022), 0.045, 1.0, color=gray),
        ObjectSpec("T_cyl_thin", "cylinder", (0.011, 0.045), 0.04, 1.0, color=gray),
        ObjectSpec("T_cyl_short_wide", "cylinder", (0.014, 0.035), 0.05, 1.0, color=gray),
        ObjectSpec("T_rod", "cylinder", (0.014, 0.13), 0.7, 0.5, color=gray),
        ObjectSpec("T_rod_thick", "cylinder", (0.017, 0.14), 0.8, 0.5, color=gray),
        ObjectSpec("T_ball_small", "sphere", (0.033,), 0.6, 0.8, pedestal=_PED, color=gray),
        ObjectSpec("T_ball_large", "sphere", (0.04,), 0.7, 0.8, pedestal=_PED, color=gray),
        ObjectSpec("T_box_flat", "box", (0.03, 0.02, 0.015), 0.15, 0.8, color=gray),
    ]
    for name, rel, kw in (
        ("T_duck", "duck_vhacd.urdf", {"mass": 0.1, "friction": 1.0}),
        ("T_mug", "objects/mug.urdf", {"mass": 0.3, "friction": 1.0, "scale": 0.8}),
    ):
        path = _pb_data(rel)
        if path.is_file():
            objs.append(ObjectSpec.from_urdf(path, name, color=gray, **kw))
    return tuple(objs)


#: Ten unseen objects for transfer (paper Table 1).
TRANSFER_OBJECTS: tuple[ObjectSpec, ...] = _transfer()


def _unseen_wide() -> tuple[tuple[ObjectSpec, GraspType], ...]:
    blue = (0.55, 0.62, 0.75, 1.0)
    prim = [  # (spec, stated type); sizes: box half extents, cylinder (radius, height)
        (ObjectSpec("U_box_standing", "box", (0.011, 0.014, 0.027), 0.06, 0.9, color=blue), _P),
        (ObjectSpec("U_box_lying", "box", (0.018, 0.012, 0.014), 0.05, 1.0, color=blue), _P),
        (ObjectSpec("U_cyl_lying", "cylinder", (0.013, 0.03), 0.03, 1.2, lying=True,
                    rolling_friction=0.0005, color=blue), _P),
        (ObjectSpec("U_cyl_dense", "cylinder", (0.013, 0.045), 0.12, 1.0, color=blue), _P),
        (ObjectSpec("U_box_tall", "box", (0.015, 0.015, 0.07), 0.5, 0.6, color=blue), _M),
        (ObjectSpec("U_rod_thin", "cylinder", (0.012, 0.14), 0.25, 0.5, color=blue), _M),
        (ObjectSpec("U_rod_long", "cylinder", (0.013, 0.16), 0.4, 0.7, color=blue), _M),
        (ObjectSpec("U_can", "cylinder", (0.028, 0.07), 0.2, 0.8, color=blue), _M),
        (ObjectSpec("U_ball_heavy", "sphere", (0.039,), 0.8, 1.0, pedestal=_PED, color=blue),
         _W),
        (ObjectSpec("U_ball_small", "sphere", (0.034,), 0.5, 0.9, pedestal=_PED, color=blue),
         _W),
        (ObjectSpec("U_ball_light", "sphere", (0.037,), 0.25, 0.8, pedestal=_PED, color=blue),
         _W),
        (ObjectSpec("U_jar", "cylinder", (0.035, 0.09), 0.15, 1.0, color=blue), _W),
    ]
    files = [  # (name, pybullet_data file, kind, scale, mass, friction, stated type)
        ("U_domino", "domino/domino.obj", "mesh", 1.3, 0.04, 0.8, _P),
        ("U_lego", "lego/lego.urdf", "urdf", 1.0, 0.03, 0.9, _P),
        ("U_bunny", "bunny.obj", "mesh", 0.035, 0.08, 0.9, _M),
        ("U_bunny_big", "bunny.obj", "mesh", 0.05, 0.4, 1.0, _W),
    ]
    out = list(prim)
    for name, rel, kind, scale, mass, mu, g in files:
        path = _pb_data(rel)
        if not path.is_file():
            continue
        if kind == "urdf":
            spec = ObjectSpec.from_urdf(path, name, scale=scale, mass=mass, friction=mu,
                                        color=blue)
        else:
            spec = ObjectSpec.from_mesh(path, mass, name, scale=scale, friction=mu, color=blue)
        out.append((spec, g))
    return tuple(out)


_WIDE = _unseen_wide()

#: The wider unseen set (``unseen_wide``): sixteen objects of other shapes, sizes, masses and
#: frictions than the training and transfer objects; see the module docstring.
UNSEEN_WIDE_OBJECTS: tuple[ObjectSpec, ...] = tuple(o for o, _ in _WIDE)

#: The grasp type stated to work on each object of :data:`UNSEEN_WIDE_OBJECTS` (checked
#: with the scripted operator's rule; the objects' own ``grasp_type`` stays ``None``, as for
#: every unseen object, so no diagnostic mode tells a learner the type).
UNSEEN_WIDE_TYPES: dict[str, GraspType] = {o.name: g for o, g in _WIDE}



def _deformable() -> ObjectSpec | None:
    try:
        import deformable_gym
    except ImportError:  # pragma: no cover - a declared dependency
        return None
    path = Path(deformable_gym.__file__).parent / "assets" / "objects" / "pillow_small.vtk"
    if not path.is_file():  # pragma: no cover
        return None
    return ObjectSpec("deformable", "soft", (0.06, 0.04, 0.025), 0.1, 0.5, path=path,
                      color=(0.55, 0.75, 0.9, 1.0), soft=SoftBodySpec())


#: The soft bag of cables (paper Sec. 4.3, Fig. 9), or ``None`` without deformable-gym's
#: meshes; see the module docstring. Its name is ``deformable``.
DEFORMABLE_OBJECT: ObjectSpec | None = _deformable()

ALL_OBJECTS: dict[str, ObjectSpec] = {
    o.name: o for o in TRAINING_OBJECTS + TRANSFER_OBJECTS + UNSEEN_WIDE_OBJECTS
    + ((DEFORMABLE_OBJECT,) if DEFORMABLE_OBJECT is not None else ())
}


def training_objects(grasp_type: GraspType | int | str | None = None) -> tuple[ObjectSpec, ...]:
    """The training objects, all or those designed for one grasp type."""
    if grasp_type is None:
        return TRAINING_OBJECTS
    g = GraspType.parse(grasp_type)
    return tuple(o for o in TRAINING_OBJECTS if o.grasp_type is g)


def get_object(name: str) -> ObjectSpec:
    """Looks an object up by name in the built-in sets.

    Raises:
        ConfigError: unknown name.
    """
    try:
        return ALL_OBJECTS[name]
    except KeyError:
        raise ConfigError(f"unknown object {name!r}; known: {sorted(ALL_OBJECTS)}") from None


_ = field  # keep dataclasses.field importable for subclasses

