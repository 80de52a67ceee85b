"""Grasp recipes (finger synergies per grasp type) and the scripted operator's approach rules.

A :class:`GraspRecipe` is one entry of the hand's grasp file (``robots/grasps/*.yaml``, whose
schema the file's header states): the wrist posture, the joint force limits, the pre-shape,
the closing stages, and the approach rule with which the scripted operator turns an object's
geometry into ``theta = [x_grasp, x_via, q_grasp]`` (paper eq. 26) in the world frame.

Approach rules (palm frame ``rh_palm``: +z towards the fingers, -y out of the palm, +x
towards the thumb):

- ``pinch_from_above``: palm down, fingers along ``finger_direction`` (snapped to the nearest
  face normal for boxes), the palm-frame ``pinch_point`` on the object's axis
  ``above_center`` above its centre.
- ``palm_on_top``: palm down, the object's centre at palm-frame ``(x, z) = object_in_palm``,
  the palm ``press`` below the object's top.
- ``side_wrap``: fingers horizontal along ``finger_direction``, thumb up, palm origin at
  ``palm_height``, the object's axis at palm-frame ``(0, -(half_width + gap), along)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.geometry import matrix_to_quat_array, quat_to_matrix_array

__all__ = [
    "ClosingStage",
    "GraspRecipe",
    "ObjectGeometry",
    "load_recipes",
    "scripted_theta",
]

_RULES = ("pinch_from_above", "palm_on_top", "side_wrap")


@dataclass(frozen=True)
class ClosingStage:
    """One closing stage: ramp ``targets`` over ``ramp * duration`` s, then hold."""

    duration: float
    ramp: float
    targets: Mapping[str, float]


@dataclass(frozen=True)
class GraspRecipe:
    """A grasp type's synergy and approach rule (one entry of the grasp file).

    Attributes:
        grasp_type: the grasp type.
        wrist: joint -> angle held through the rollout.
        efforts: ``J_hand`` force limits in the order of ``joint_names``.
        joint_names: the hand joints, in the robot model's order.
        preshape: ``J_hand`` joint angles at the start (wrist included).
        stages: the closing stages.
        approach: the approach rule's parameters (``rule`` plus its keys).
    """

    grasp_type: GraspType
    wrist: Mapping[str, float]
    efforts: np.ndarray
    joint_names: tuple[str, ...]
    preshape: np.ndarray
    stages: tuple[ClosingStage, ...]
    approach: Mapping[str, Any]

    def stage_targets(self) -> list[np.ndarray]:
        """``J_hand`` target vectors after each stage (cumulative)."""
        out, q = [], self.preshape.copy()
        for st in self.stages:
            q = q.copy()
            for n, v in st.targets.items():
                q[self.joint_names.index(n)] = v
            out.append(q)
        return out

    @property
    def closing_duration(self) -> float:
        return float(sum(s.duration for s in self.stages))

    @classmethod
    def from_mapping(
        cls, grasp_type: GraspType, data: Mapping[str, Any], joint_names: Sequence[str],
        limits: Mapping[str, tuple[float, float]] | None = None, source: str = "grasp file",
    ) -> GraspRecipe:
        """Parses and validates one entry.

        Args:
            grasp_type: the type the entry is for.
            data: the entry.
            joint_names: the hand joints of the robot (model order).
            limits: joint -> (lower, upper); targets outside are rejected.
            source: named in error messages.

        Raises:
            ConfigError: unknown joints, bad numbers, a missing key or an unknown rule.
        """
        names = tuple(joint_names)
        where = f"{source} [{grasp_type.label}]"

        def angles(key: str, m: Any) -> dict[str, float]:
            if m is None:
                return {}
            if not isinstance(m, Mapping):
                raise ConfigError(f"{where}: {key} must be a mapping joint -> angle, got {m!r}")
            out = {}
            for k, v in m.items():
                if k not in names:
                    raise ConfigError(
                        f"{where}: {key} names joint {k!r}, which the hand does not have; "
                        f"known: {list(names)}"
                    )
                if not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"{where}: {key}.{k} must be a finite number, got {v!r}")
                if limits and k in limits:
                    lo, hi = limits[k]
                    if not lo - 1e-6 <= v <= hi + 1e-6:
                        raise ConfigError(
                            f"{where}: {key}.{k} = {v} is outside the joint's limits [{lo}, {hi}]"
                        )
                out[k] = float(v)
            return out

        for key in ("stages", "approach"):
            if key not in data:
                raise ConfigError(f"{where}: missing key {key!r}")
        wrist = angles("wrist", data.get("wrist"))
        pre = angles("preshape", data.get("preshape"))
        preshape = np.zeros(len(names))
        for n, v in {**pre, **wrist}.items():
            preshape[names.index(n)] = v
        eff_map = data.get("efforts", {}) or {}
        if not isinstance(eff_map, Mapping):
            raise ConfigError(f"{where}: efforts must be a mapping, got {eff_map!r}")
        default = eff_map.get("default", 2.0)
        efforts = np.full(len(names), float(default))
        for k, v in eff_map.items():
            if k == "default":
                continue
            if not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"{where}: efforts.{k} must be > 0, got {v!r}")
            hit = [i for i, n in enumerate(names) if n == k or f"_{k}J" in n]
            if not hit:
                raise ConfigError(f"{where}: efforts key {k!r} matches no hand joint")
            efforts[hit] = float(v)
        if not np.all(efforts > 0):
            raise ConfigError(f"{where}: efforts must be > 0")
        stages_raw = data["stages"]
        if not isinstance(stages_raw, Sequence) or not stages_raw:
            raise ConfigError(f"{where}: stages must be a non-empty list")
        stages = []
        for i, s in enumerate(stages_raw):
            if not isinstance(s, Mapping):
                raise ConfigError(f"{where}: stage {i} must be a mapping")
            d, r = s.get("duration"), s.get("ramp", 0.7)
            if not isinstance(d, (int, float)) or not d > 0:
                raise ConfigError(f"{where}: stage {i} duration must be > 0, got {d!r}")
            if not isinstance(r, (int, float)) or not 0 < r <= 1:
                raise ConfigError(f"{where}: stage {i} ramp must be in (0, 1], got {r!r}")
            stages.append(ClosingStage(float(d), float(r), angles(f"stages[{i}].targets",
                                                                    s.get("targets"))))
        approach = data["approach"]
        if not isinstance(approach, Mapping) or approach.get("rule") not in _RULES:
            raise ConfigError(
                f"{where}: approach.rule must be one of {_RULES}, got "
                f"{approach.get('rule') if isinstance(approach, Mapping) else approach!r}"
            )
        return cls(grasp_type, wrist, efforts, names, preshape, tuple(stages), dict(approach))


def load_recipes(
    grasps: Mapping[str, Mapping[str, Any]], joint_names: Sequence[str],
    limits: Mapping[str, tuple[float, float]] | None = None, source: str = "grasp file",
) -> dict[GraspType, GraspRecipe]:
    """Parses a grasp file's entries (grasp-type name -> mapping) into recipes.

    Raises:
        ConfigError: an entry names an unknown grasp type or is invalid.
    """
    out = {}
    for name, data in grasps.items():
        try:
            g = GraspType.parse(name)
        except ValueError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        out[g] = GraspRecipe.from_mapping(g, data, joint_names, limits, source)
    return out


class ObjectGeometry(NamedTuple):
    """What the scripted operator knows of an object.

    Attributes:
        center: ``3`` centre of the object's bounding box (world).
        top: height of the object's top above the table (m).
        half_width: horizontal half width (radius of a cylinder or sphere) (m).
        yaw: object yaw (rad).
        is_box: whether its sides are flat faces (pinch directions snap to faces).
    """

    center: np.ndarray
    top: float
    half_width: float
    yaw: float
    is_box: bool = False


def _palm_rotation(z_dir: np.ndarray, y_dir: np.ndarray) -> np.ndarray:
    z = z_dir / np.linalg.norm(z_dir)
    y = y_dir - (y_dir @ z) * z
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scripted_theta(
    recipe: GraspRecipe,
    geometry: ObjectGeometry,
    tool_position: Sequence[float],
    tool_quaternion: Sequence[float],
    rng: np.random.Generator | None = None,
    jitter_scale: float = 1.0,
) -> np.ndarray:
    """The scripted operator: theta for a grasp type from the object's geometry.

    Args:
        recipe: the grasp type's recipe (its ``approach`` rule).
        geometry: the object's geometry.
        tool_position: ``3`` tool-frame origin in the palm frame (robot description).
        tool_quaternion: ``4`` tool-frame orientation in the palm frame (w, x, y, z).
        rng: adds natural variation (the rule's ``jitter``: Gaussian position noise, yaw
            noise about the vertical) when given.
        jitter_scale: multiplies the jitter.

    Returns:
        ``10`` theta ``[x_grasp, x_via, q_grasp]`` of the tool frame in the world frame.
    """
    a = recipe.approach
    rule = a["rule"]
    c = np.asarray(geometry.center, dtype=np.float64)
    fdir = np.asarray(a.get("finger_direction", (0.0, -1.0, 0.0)), dtype=np.float64)
    fdir[2] = 0.0
    fdir /= np.linalg.norm(fdir)
    if geometry.is_box:
        # snap the finger direction to the box face normal nearest to the nominal one
        yaw = geometry.yaw
        ang = math.atan2(fdir[1], fdir[0]) - yaw
        ang = round(ang / (math.pi / 2)) * (math.pi / 2) + yaw
        fdir = np.array([math.cos(ang), math.sin(ang), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    if rule == "pinch_from_above":
        r = _palm_rotation(fdir, up)
        target = c + np.array([0.0, 0.0, float(a.get("above_center", 0.0))])
        palm = target - r @ np.asarray(a["pinch_point"], dtype=np.float64)
        via = palm + np.asarray(a.get("via_offset", (0, 0, 0.06)), dtype=np.float64)
    elif rule == "palm_on_top":
        r = _palm_rotation(fdir, up)
        ox, oz = a["object_in_palm"]
        depth = geometry.top - c[2]
        palm = c - r @ np.array([ox, -depth, oz]) - np.array([0.0, 0.0, float(a.get("press", 0))])
        via = palm + np.asarray(a.get("via_offset", (0, 0, 0.08)), dtype=np.float64)
    else:  # side_wrap
        y = np.cross(fdir, up)  # palm -y faces the object; palm x = y x z = up (thumb up)
        r = _palm_rotation(fdir, y)
        palm = c - r @ np.array([0.0, -(geometry.half_width + float(a["gap"])), float(a["along"])])
        palm[2] = float(a["palm_height"])
        via = palm + r @ np.asarray(a.get("via_offset_palm", (0, 0.05, -0.03)), dtype=np.float64)
    if rng is not None:
        jit = a.get("jitter", {}) or {}
        sp = float(jit.get("position", 0.0)) * jitter_scale
        sy = float(jit.get("yaw", 0.0)) * jitter_scale
        dp = rng.normal(scale=sp, size=3) * np.array([1.0, 1.0, 0.5])
        dyaw = rng.normal(scale=sy)
        rz = _rotz(dyaw)
        palm, via = palm + dp, via + dp
        r = rz @ r
    rt = quat_to_matrix_array(tool_quaternion)
    tool_pos = palm + r @ np.asarray(tool_position, dtype=np.float64)
    via_tool = via + r @ np.asarray(tool_position, dtype=np.float64)
    q = matrix_to_quat_array(r @ rt)
    return np.concatenate([tool_pos, via_tool, q])
