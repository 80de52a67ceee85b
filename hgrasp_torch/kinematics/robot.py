"""Robot descriptions (``robots/*.yaml``) and the combined URDF they build.

A robot is one YAML file: an optional arm (a URDF, its base pose in the world, the arm joints,
a home and a rest pose), a hand (a URDF, its root link, a rest posture), the mount joint that
fixes the hand's root link to the arm's flange, the tool frame (the frame that
``theta = [x_grasp, x_via, q_grasp]`` refers to), the fingers' tip and contact links, the palm
links, the links whose collisions with the scene are filtered, body points for the collision
cost, and a relative path to the per-hand grasp file. A new robot is a new file, not new code.

Asset paths in a description are one of

- ``<module>://<path>``: a file inside an installed Python package's directory, for example
  ``pybullet_data://kuka_iiwa/model.urdf`` or
  ``deformable_gym://assets/robots/urdf/shadow_hand.urdf``;
- an absolute path;
- a path relative to the description file.

:meth:`RobotDescription.urdf_path` writes ONE combined URDF (arm + fixed mount joint + hand,
every mesh path made absolute) into a cache directory (``$HGRASP_CACHE_DIR`` or
``~/.cache/hgrasp_torch``) keyed by a hash of the description and of the asset files; the same
file drives PyBullet and pytorch-kinematics.

Descriptions are looked up by name in ``$HGRASP_ROBOTS_DIR`` (if set), then in the ``robots/``
folder at the repository root (next to the ``hgrasp_torch`` package in a checkout or an
editable install).

Example::

    desc = RobotDescription.load("iiwa_shadow")
    urdf = desc.urdf_path()          # combined URDF, cached
    desc.grasp("precision")          # the grasp file's entry, a dict
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from hgrasp_torch.environment import FINGERS
from hgrasp_torch.exceptions import AssetError, ConfigError

__all__ = [
    "DEFAULT_ROBOT",
    "ArmSpec",
    "HandSpec",
    "MountSpec",
    "ToolSpec",
    "FingerSpec",
    "RobotDescription",
    "robots_dir",
    "cache_dir",
    "resolve_asset",
    "rpy_to_quaternion",
]

#: Name of the default robot description (``robots/iiwa_shadow.yaml``).
DEFAULT_ROBOT = "iiwa_shadow"

#: Bump when the combined-URDF builder changes what it writes (invalidates the cache).
_BUILDER_VERSION = "3"


def robots_dir() -> Path:
    """The folder robot descriptions are looked up in by name.

    ``$HGRASP_ROBOTS_DIR`` if set, else ``robots/`` at the repository root (the parent of the
    ``hgrasp_torch`` package folder, which is where it lives in a checkout and in an editable
    install).
    """
    env = os.environ.get("HGRASP_ROBOTS_DIR")
    if env:
        return Path(env).expanduser().resolve()
    return (Path(__file__).resolve().parents[2] / "robots").resolve()


def cache_dir() -> Path:
    """Where combined URDFs are written: ``$HGRASP_CACHE_DIR`` or ``~/.cache/hgrasp_torch``."""
    env = os.environ.get("HGRASP_CACHE_DIR")
    base = Path(env).expanduser() if env else Path.home() / ".cache" / "hgrasp_torch"
    return base.resolve()


def resolve_asset(ref: str, relative_to: Path, *, key: str, source: Path | str) -> Path:
    """Resolves an asset reference of a description to an existing absolute path.

    Args:
        ref: ``<module>://<path>``, an absolute path, or a path relative to ``relative_to``.
        relative_to: folder relative paths are taken from (the description's folder).
        key: the description key the reference came from (for the error message).
        source: the description file (for the error message).

    Raises:
        AssetError: the module is not installed or the file does not exist.
    """
    if "://" in ref:
        module, _, rest = ref.partition("://")
        spec = importlib.util.find_spec(module)
        if spec is None or not spec.submodule_search_locations:
            raise AssetError(
                f"{source}: key {key!r} refers to {ref!r}, but Python package {module!r} is "
                f"not installed (expected an importable package whose folder holds {rest!r}); "
                f"install it or give an absolute path"
            )
        path = Path(list(spec.submodule_search_locations)[0]) / rest
    else:
        path = Path(ref).expanduser()
        if not path.is_absolute():
            path = relative_to / path
    path = path.resolve()
    if not path.is_file():
        raise AssetError(
            f"{source}: key {key!r} refers to {ref!r}, resolved to {path}, which does not "
            f"exist; fix the path (use <module>://<path>, an absolute path, or a path relative "
            f"to the description file)"
        )
    return path


def rpy_to_quaternion(rpy: Sequence[float]) -> tuple[float, float, float, float]:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a (w, x, y, z) quaternion."""
    r, p, y = (0.5 * float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    yy = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    n = math.sqrt(w * w + x * x + yy * yy + z * z)
    return (w / n, x / n, yy / n, z / n)


# --------------------------------------------------------------------------------------------
# Specs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmSpec:
    """The arm of a robot description.

    Attributes:
        urdf: reference to the arm URDF as written in the description.
        urdf_file: the resolved absolute path.
        base_link: the arm URDF's root link.
        flange_link: the link the hand is mounted on.
        joints: the arm joint names, in the canonical order (base to flange).
        home: ``J_arm`` home pose (rad).
        rest: ``J_arm`` rest pose the IK's null-space pull goes to (rad).
    """

    urdf: str
    urdf_file: Path
    base_link: str
    flange_link: str
    joints: tuple[str, ...]
    home: tuple[float, ...]
    rest: tuple[float, ...]


@dataclass(frozen=True)
class HandSpec:
    """The hand of a robot description.

    Attributes:
        urdf: reference to the hand URDF as written in the description.
        urdf_file: the resolved absolute path.
        root_link: the hand URDF's root link (mounted on the flange, or the free base).
        rest: hand joint name -> rest angle (rad); hand joints not named rest at 0 (clamped
            into their limits).
    """

    urdf: str
    urdf_file: Path
    root_link: str
    rest: Mapping[str, float]


@dataclass(frozen=True)
class MountSpec:
    """The fixed joint from the arm's flange to the hand's root link (URDF origin)."""

    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]


@dataclass(frozen=True)
class ToolSpec:
    """The tool frame that theta's ``x_grasp``/``q_grasp`` refer to.

    Attributes:
        link: the link the tool frame is fixed to (the palm).
        position: ``3`` offset of the tool frame's origin in ``link``'s frame (m).
        quaternion: ``4`` (w, x, y, z) orientation of the tool frame in ``link``'s frame.
        axes: a human-readable statement of the tool frame's axes (from the description).
    """

    link: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    axes: str = ""


@dataclass(frozen=True)
class FingerSpec:
    """One finger: its tip frame and the links whose contacts count as this finger's."""

    name: str
    tip: str
    links: tuple[str, ...]


@dataclass(frozen=True)
class RobotDescription:
    """A robot description loaded from ``robots/<name>.yaml`` (see the module docstring).

    Attributes:
        name: the description's name.
        source: the YAML file it was loaded from.
        arm: the arm, or ``None`` for a free-floating hand.
        hand: the hand.
        mount: the mount joint, or ``None`` for a free-floating hand.
        base_position: ``3`` world position of the root link's URDF frame (the arm's base, or
            the free hand's initial root pose).
        base_quaternion: ``4`` (w, x, y, z) world orientation of the root link's URDF frame.
        fixed_base: whether the root is fixed in the world (True for an arm); a free hand is
            moved by a constraint in simulation.
        tool: the tool frame.
        fingers: finger name -> :class:`FingerSpec`, in :data:`FINGERS` order.
        palm_links: links whose contacts count as the palm's.
        collision_filtered_links: links whose collisions with table, objects and obstacles are
            switched off in simulation.
        body_points: link name -> tuple of ``(x, y, z, radius)`` in that link's frame (m);
            radius 0 where the file gave only ``[x, y, z]``.
        grasps_file: the per-hand grasp file (resolved path; may not exist yet), or ``None``.
        raw: the parsed YAML mapping.
    """

    name: str
    source: Path
    arm: ArmSpec | None
    hand: HandSpec
    mount: MountSpec | None
    base_position: tuple[float, float, float]
    base_quaternion: tuple[float, float, float, float]
    fixed_base: bool
    tool: ToolSpec
    fingers: Mapping[str, FingerSpec]
    palm_links: tuple[str, ...]
    collision_filtered_links: tuple[str, ...]
    body_points: Mapping[str, tuple[tuple[float, float, float, float], ...]]
    grasps_file: Path | None
    raw: Mapping[str, Any] = field(repr=False, compare=False)

    # ---------------------------------------------------------------------------- loading
    @classmethod
    def load(cls, name_or_path: str | os.PathLike[str] = DEFAULT_ROBOT) -> RobotDescription:
        """Loads and validates a description by name (``robots/<name>.yaml``) or by path.

        Raises:
            AssetError: the description or a URDF it names does not exist.
            ConfigError: a key is missing, has the wrong type, or names a joint/link that the
                URDFs do not have.
        """
        path = _find_description(name_or_path)
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc}); fix the syntax") from exc
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"{path}: expected a mapping at the top level, got {type(data).__name__}"
            )
        return _parse(data, path)

    def __hash__(self) -> int:
        return hash((self.name, str(self.source)))

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        # read-only mappings do not pickle: a description travels (to worker processes) as its
        # file and is loaded again there
        return (RobotDescription.load, (str(self.source),))

    # ---------------------------------------------------------------------------- queries
    @property
    def has_arm(self) -> bool:
        """Whether the robot has an arm (False for a free-floating hand)."""
        return self.arm is not None

    @property
    def root_link(self) -> str:
        """The root link of the combined URDF (arm base, or the hand's root)."""
        return self.arm.base_link if self.arm is not None else self.hand.root_link

    @property
    def arm_joint_names(self) -> tuple[str, ...]:
        """Arm joint names (empty for a free-floating hand)."""
        return self.arm.joints if self.arm is not None else ()

    def grasps(self) -> Mapping[str, Mapping[str, Any]]:
        """The per-hand grasp file parsed into grasp-type name -> mapping.

        Returns an empty mapping when the description names no grasp file or the file does not
        exist yet. The schema of each entry belongs to the simulation; the loader only checks
        that the file is a mapping of names to mappings (a top-level ``grasps:`` key is
        unwrapped).

        Raises:
            ConfigError: the file exists but is not a mapping of names to mappings.
        """
        if self.grasps_file is None or not self.grasps_file.is_file():
            return MappingProxyType({})
        try:
            data = yaml.safe_load(self.grasps_file.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{self.grasps_file}: not valid YAML ({exc})") from exc
        if isinstance(data, Mapping) and isinstance(data.get("grasps"), Mapping):
            data = data["grasps"]
        if not isinstance(data, Mapping) or not all(isinstance(v, Mapping) for v in data.values()):
            raise ConfigError(
                f"{self.grasps_file}: expected a mapping grasp-type name -> mapping, got "
                f"{type(data).__name__}; see robots/README.md"
            )
        return MappingProxyType({str(k).lower(): dict(v) for k, v in data.items()})

    def grasp(self, grasp_type: Any) -> Mapping[str, Any]:
        """The grasp file's entry for one grasp type (a GraspType, its name or its value).

        Raises:
            ConfigError: the grasp file is missing or has no entry for that type.
        """
        from hgrasp_torch.environment import GraspType

        try:
            key = GraspType.parse(grasp_type).label
        except ValueError:
            key = str(grasp_type).lower()
        table = self.grasps()
        if key not in table:
            where = (
                f"grasp file {self.grasps_file} does not exist yet"
                if self.grasps_file is not None and not self.grasps_file.is_file()
                else f"grasp file {self.grasps_file} has entries {sorted(table)}"
                if self.grasps_file is not None
                else "the description names no grasp file (key 'grasps')"
            )
            raise ConfigError(
                f"robot {self.name!r} has no grasp {key!r}: {where}; add the entry to the grasp "
                f"file"
            )
        return table[key]

    # ---------------------------------------------------------------------------- URDF
    def urdf_text(self) -> str:
        """The combined URDF as a string (arm + fixed mount + hand, absolute mesh paths)."""
        return _build_combined_urdf(self)

    def urdf_path(self) -> Path:
        """Writes (once) and returns the combined URDF in the cache directory.

        The file name carries a hash of the description, the asset files and the builder
        version, so a changed description or asset gives a new file. Writes are atomic.
        """
        h = hashlib.sha256()
        h.update(_BUILDER_VERSION.encode())
        h.update(self.source.read_bytes())
        for f in ([self.arm.urdf_file] if self.arm else []) + [self.hand.urdf_file]:
            h.update(str(f).encode())
            h.update(f.read_bytes())
        out_dir = cache_dir() / "urdf"
        out = out_dir / f"{self.name}-{h.hexdigest()[:16]}.urdf"
        if out.is_file():
            return out
        text = self.urdf_text()
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=out_dir, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, out)
        except OSError as exc:
            raise AssetError(
                f"cannot write the combined URDF to {out_dir} ({exc}); set HGRASP_CACHE_DIR to "
                f"a writable folder"
            ) from exc
        return out


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def _find_description(name_or_path: str | os.PathLike[str]) -> Path:
    s = os.fspath(name_or_path)
    cand = Path(s).expanduser()
    if cand.suffix in (".yaml", ".yml") or cand.is_file() or os.sep in s:
        if cand.is_file():
            return cand.resolve()
        raise AssetError(
            f"robot description {s!r} does not exist; give an existing .yaml path or a name in "
            f"{robots_dir()}"
        )
    folder = robots_dir()
    for ext in (".yaml", ".yml"):
        p = folder / f"{s}{ext}"
        if p.is_file():
            return p.resolve()
    known = sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []
    raise AssetError(
        f"no robot description named {s!r} in {folder} (known: {known}); pass a path to a "
        f".yaml file or set HGRASP_ROBOTS_DIR"
    )


class _Reader:
    """Typed access to a YAML mapping with errors that name the key and the file."""

    def __init__(self, data: Mapping[str, Any], source: Path, prefix: str = "") -> None:
        self.data, self.source, self.prefix = data, source, prefix

    def _k(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(
            f"{self.source}: key {self._k(key)!r}: expected {expected}, got {got!r}; fix the "
            f"description (see robots/README.md)"
        )

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def get(self, key: str, default: Any = ...) -> Any:
        if key not in self.data or self.data[key] is None:
            if default is ...:
                raise ConfigError(
                    f"{self.source}: missing required key {self._k(key)!r}; add it (see "
                    f"robots/README.md)"
                )
            return default
        return self.data[key]

    def str_(self, key: str, default: Any = ...) -> str:
        v = self.get(key, default)
        if not isinstance(v, str) or not v:
            raise self.fail(key, "a non-empty string", v)
        return v

    def bool_(self, key: str, default: Any = ...) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, "true or false", v)
        return v

    def vec(self, key: str, n: int, default: Any = ...) -> tuple[float, ...]:
        v = self.get(key, default)
        if (
            not isinstance(v, Sequence)
            or isinstance(v, str)
            or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            or not all(math.isfinite(float(x)) for x in v)
        ):
            raise self.fail(key, f"a list of {n} finite numbers", v)
        return tuple(float(x) for x in v)

    def strs(self, key: str, default: Any = ...) -> tuple[str, ...]:
        v = self.get(key, default)
        if (
            not isinstance(v, Sequence)
            or isinstance(v, str)
            or not all(isinstance(x, str) for x in v)
        ):
            raise self.fail(key, "a list of strings", v)
        return tuple(v)

    def sub(self, key: str, default: Any = ...) -> _Reader:
        v = self.get(key, default)
        if not isinstance(v, Mapping):
            raise self.fail(key, "a mapping", v)
        return _Reader(v, self.source, f"{self._k(key)}.")


def _urdf_joints_links(path: Path) -> tuple[dict[str, ET.Element], set[str]]:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise AssetError(f"{path}: not a readable URDF ({exc})") from exc
    joints = {j.get("name", ""): j for j in root.findall("joint")}
    links = {lk.get("name", "") for lk in root.findall("link")}
    return joints, links


def _parse(data: Mapping[str, Any], path: Path) -> RobotDescription:
    r = _Reader(data, path)
    folder = path.parent
    name = r.str_("name", path.stem)

    # hand
    h = r.sub("hand")
    hand_ref = h.str_("urdf")
    hand_file = resolve_asset(hand_ref, folder, key="hand.urdf", source=path)
    hand_joints, hand_links = _urdf_joints_links(hand_file)
    hand_root = h.str_("root_link")
    if hand_root not in hand_links:
        raise h.fail("root_link", f"a link of {hand_file.name}", hand_root)
    rest_raw = h.get("rest", {})
    if not isinstance(rest_raw, Mapping):
        raise h.fail("rest", "a mapping joint name -> angle", rest_raw)
    actuated_hand = {n for n, j in hand_joints.items() if j.get("type") != "fixed"}
    rest: dict[str, float] = {}
    for jn, v in rest_raw.items():
        if jn not in actuated_hand:
            raise h.fail(f"rest.{jn}", f"an actuated joint of {hand_file.name}", jn)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise h.fail(f"rest.{jn}", "a finite number (rad)", v)
        rest[str(jn)] = float(v)
    hand = HandSpec(hand_ref, hand_file, hand_root, MappingProxyType(rest))
    all_links = set(hand_links)

    # arm + mount
    arm = mount = None
    if r.has("arm"):
        a = r.sub("arm")
        arm_ref = a.str_("urdf")
        arm_file = resolve_asset(arm_ref, folder, key="arm.urdf", source=path)
        arm_joints, arm_links = _urdf_joints_links(arm_file)
        clash = arm_links & hand_links
        if clash:
            raise ConfigError(
                f"{path}: the arm and hand URDFs share link names {sorted(clash)}; they must "
                f"be distinct to be combined"
            )
        joints = a.strs("joints")
        for jn in joints:
            if jn not in arm_joints or arm_joints[jn].get("type") == "fixed":
                raise a.fail("joints", f"actuated joints of {arm_file.name}", jn)
        base_link = a.str_("base_link")
        flange = a.str_("flange_link")
        for key, lk in (("base_link", base_link), ("flange_link", flange)):
            if lk not in arm_links:
                raise a.fail(key, f"a link of {arm_file.name}", lk)
        n = len(joints)
        home = a.vec("home", n)
        rest_arm = a.vec("rest", n, list(home))
        arm = ArmSpec(arm_ref, arm_file, base_link, flange, joints, home, rest_arm)
        m = r.sub("mount")
        mount = MountSpec(
            parent=m.str_("parent", flange),
            child=m.str_("child", hand_root),
            xyz=m.vec("xyz", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
            rpy=m.vec("rpy", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        )
        if mount.parent not in arm_links:
            raise m.fail("parent", f"a link of {arm_file.name}", mount.parent)
        if mount.child != hand_root:
            raise m.fail("child", f"the hand's root link {hand_root!r}", mount.child)
        all_links |= arm_links
    elif r.has("mount"):
        raise ConfigError(f"{path}: key 'mount' given without an 'arm'; remove it or add the arm")

    # base
    b = r.sub("base", {})
    base_pos = b.vec("position", 3, [0.0, 0.0, 0.0])
    if b.has("quaternion") and b.has("rpy"):
        raise ConfigError(f"{path}: give base.quaternion or base.rpy, not both")
    if b.has("rpy"):
        base_quat = rpy_to_quaternion(b.vec("rpy", 3))
    else:
        base_quat = _unit_quat(b, "quaternion", [1.0, 0.0, 0.0, 0.0])
    fixed_base = b.bool_("fixed", arm is not None)

    # tool
    t = r.sub("tool")
    tool_link = t.str_("link")
    if tool_link not in all_links:
        raise t.fail("link", "a link of the robot", tool_link)
    if t.has("quaternion") and t.has("rpy"):
        raise ConfigError(f"{path}: give tool.quaternion or tool.rpy, not both")
    tool_quat = (
        rpy_to_quaternion(t.vec("rpy", 3))
        if t.has("rpy")
        else _unit_quat(t, "quaternion", [1.0, 0.0, 0.0, 0.0])
    )
    tool = ToolSpec(
        tool_link,
        t.vec("position", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        tool_quat,
        str(t.get("axes", "")),
    )

    # fingers
    f = r.sub("fingers")
    fingers: dict[str, FingerSpec] = {}
    unknown = set(f.data) - set(FINGERS)
    if unknown:
        raise f.fail(sorted(unknown)[0], f"one of {list(FINGERS)}", sorted(unknown)[0])
    for fn in FINGERS:
        if not f.has(fn):
            continue
        fr = f.sub(fn)
        tip = fr.str_("tip")
        links = fr.strs("links")
        for lk in (tip, *links):
            if lk not in all_links:
                raise fr.fail("links", "links of the robot", lk)
        fingers[fn] = FingerSpec(fn, tip, links)
    if not fingers:
        raise ConfigError(f"{path}: key 'fingers' names no finger; expected some of {FINGERS}")

    def _links(key: str) -> tuple[str, ...]:
        names = r.strs(key, [])
        for lk in names:
            if lk not in all_links:
                raise r.fail(key, "links of the robot", lk)
        return names

    palm_links = _links("palm_links")
    filtered = _links("collision_filtered_links")

    # body points
    bp_raw = r.get("body_points", {})
    if not isinstance(bp_raw, Mapping):
        raise r.fail("body_points", "a mapping link -> list of [x, y, z]", bp_raw)
    body_points: dict[str, tuple[tuple[float, float, float, float], ...]] = {}
    for lk, pts in bp_raw.items():
        if lk not in all_links:
            raise r.fail(f"body_points.{lk}", "a link of the robot", lk)
        if not isinstance(pts, Sequence) or isinstance(pts, str):
            raise r.fail(f"body_points.{lk}", "a list of [x, y, z]", pts)
        sub = _Reader({str(i): p for i, p in enumerate(pts)}, path, f"body_points.{lk}.")
        parsed = []
        for i, p in enumerate(pts):
            n = len(p) if isinstance(p, Sequence) and not isinstance(p, str) else 0
            v = sub.vec(str(i), 4 if n == 4 else 3)
            if len(v) == 4 and v[3] < 0:
                raise sub.fail(str(i), "a radius >= 0 as the fourth value", list(v))
            parsed.append(v if len(v) == 4 else (*v, 0.0))
        body_points[str(lk)] = tuple(parsed)  # type: ignore[assignment]

    grasps_ref = r.get("grasps", None)
    grasps_file = None
    if grasps_ref is not None:
        if not isinstance(grasps_ref, str):
            raise r.fail("grasps", "a path relative to the description", grasps_ref)
        gp = Path(grasps_ref).expanduser()
        grasps_file = (gp if gp.is_absolute() else folder / gp).resolve()

    return RobotDescription(
        name=name,
        source=path,
        arm=arm,
        hand=hand,
        mount=mount,
        base_position=base_pos,  # type: ignore[arg-type]
        base_quaternion=base_quat,
        fixed_base=fixed_base,
        tool=tool,
        fingers=MappingProxyType(fingers),
        palm_links=palm_links,
        collision_filtered_links=filtered,
        body_points=MappingProxyType(body_points),
        grasps_file=grasps_file,
        raw=MappingProxyType(dict(data)),
    )


def _unit_quat(r: _Reader, key: str, default: Any) -> tuple[float, float, float, float]:
    q = r.vec(key, 4, default)
    n = math.sqrt(sum(x * x for x in q))
    if n < 1e-9:
        raise r.fail(key, "a non-zero (w, x, y, z) quaternion", list(q))
    return tuple(x / n for x in q)  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# Combined URDF
# --------------------------------------------------------------------------------------------

_DROP_TAGS = ("gazebo", "transmission")


def _absolutise(root: ET.Element, urdf_file: Path) -> None:
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename")
        if not fn:
            continue
        if fn.startswith("package://") or fn.startswith("file://"):
            continue
        p = Path(fn)
        if not p.is_absolute():
            # Relative to the URDF's folder; failing that, relative to an ancestor folder (the
            # deformable-gym hand URDFs write ../meshes for assets/meshes, two levels up).
            for base in (urdf_file.parent, *urdf_file.parent.parents):
                cand = (base / p).resolve()
                if cand.is_file():
                    p = cand
                    break
            else:
                raise AssetError(
                    f"{urdf_file}: mesh {fn!r} is not found relative to the URDF's folder or "
                    f"any folder above it; install the package's assets or fix the URDF"
                )
        elif not p.is_file():
            raise AssetError(f"{urdf_file}: mesh {fn!r} does not exist")
        mesh.set("filename", str(p))


def _load_tree(urdf_file: Path) -> ET.Element:
    try:
        root = ET.parse(urdf_file).getroot()
    except ET.ParseError as exc:
        raise AssetError(f"{urdf_file}: not a readable URDF ({exc})") from exc
    for tag in _DROP_TAGS:
        for el in root.findall(tag):
            root.remove(el)
    # stray <axis> tags inside visuals/collisions (the Shadow Hand's metacarpal) are not URDF
    for link in root.findall("link"):
        for part in (*link.findall("visual"), *link.findall("collision")):
            for ax in part.findall("axis"):
                part.remove(ax)
    _absolutise(root, urdf_file)
    return root


def _build_combined_urdf(desc: RobotDescription) -> str:
    hand = _load_tree(desc.hand.urdf_file)
    if desc.arm is None:
        hand.set("name", desc.name)
        return ET.tostring(hand, encoding="unicode")
    arm = _load_tree(desc.arm.urdf_file)
    out = ET.Element("robot", {"name": desc.name})
    seen_materials: set[str] = set()
    for src in (arm, hand):
        for el in list(src):
            if el.tag == "material":
                nm = el.get("name", "")
                if nm in seen_materials:
                    continue
                seen_materials.add(nm)
            out.append(el)
    if desc.mount is None:
        raise ConfigError(f"{desc.source}: an arm needs a 'mount' (flange -> hand root link)")
    j = ET.SubElement(out, "joint", {"name": "hgrasp_mount", "type": "fixed"})
    ET.SubElement(j, "parent", {"link": desc.mount.parent})
    ET.SubElement(j, "child", {"link": desc.mount.child})
    ET.SubElement(
        j,
        "origin",
        {
            "xyz": " ".join(repr(float(x)) for x in desc.mount.xyz),
            "rpy": " ".join(repr(float(x)) for x in desc.mount.rpy),
        },
    )
    return ET.tostring(out, encoding="unicode")
