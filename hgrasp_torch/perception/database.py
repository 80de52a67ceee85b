"""The contact database D_contact of successful grasps, one list of patches per grasp type.

Paper Section 3.2: "This database of contact information consists of local point clouds of
contact surface of each finger for successful grasps." A :class:`ContactPatch` is the
finger-labelled cloud of object points within ``radius`` of each finger's contact points
(each point belongs to the finger whose contact is nearest), with each finger's contact
centre (mean of its contact points) and the outward surface normal there. Patches are
stored in the object's frame when the object pose is given (so a patch keeps its meaning
when the object moves), else in the world frame; :attr:`ContactPatch.frame` says which.

The database grows by trial and error (:meth:`ContactDatabase.add` after every successful
grasp, starting from demonstrations). A new patch that is a near duplicate of a stored one
of the same grasp type is merged into it (the stored patch's ``count`` grows; its points
stay): two patches are near duplicates when they have the same fingers and, after the best
rigid alignment of their finger centres and normal tips (``centre + radius * normal``), no
centre or tip is farther than ``merge_tolerance`` from its partner (single-finger patches
are compared where they are stored, without alignment). At most
``max_patches_per_type`` patches are kept per grasp type; beyond that the patch with the
least support (smallest ``count``, oldest first) is dropped.

:meth:`ContactDatabase.save` writes one ``.npz`` file (float64 arrays plus a JSON index
stored as bytes, no pickle); :meth:`ContactDatabase.load` restores it exactly.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.environment import FINGERS, GraspType
from hgrasp_torch.exceptions import InputError, PointCloudError, RunStoreError, ShapeError
from hgrasp_torch.geometry import pose_rotation_translation
from hgrasp_torch.perception.cloud import as_cloud, knn

__all__ = ["ContactPatch", "ContactDatabase", "AddResult"]

_FORMAT = "hgrasp-contact-db"
_VERSION = 1


@dataclass(frozen=True, eq=False)
class ContactPatch:
    """One successful grasp's contact surface.

    Attributes:
        grasp_type: the grasp type it belongs to.
        fingers: ``F`` finger names, in :data:`~hgrasp_torch.environment.FINGERS` order.
        points: ``n x 3`` float64 object points of all finger regions.
        labels: ``n`` long, index into ``fingers`` of each point.
        centers: ``F x 3`` contact centre of each finger.
        normals: ``F x 3`` unit outward surface normal at each centre.
        frame: ``"object"`` or ``"world"``.
        count: how many successful grasps were merged into this patch.
        serial: insertion number within the database (age).
    """

    grasp_type: GraspType
    fingers: tuple[str, ...]
    points: Tensor
    labels: Tensor
    centers: Tensor
    normals: Tensor
    frame: str
    count: int = 1
    serial: int = 0

    def finger_points(self, finger: str) -> Tensor:
        """``n_f x 3`` points of one finger's region."""
        if finger not in self.fingers:
            raise InputError(f"patch has fingers {self.fingers}, not {finger!r}")
        return self.points[self.labels == self.fingers.index(finger)]

    def center(self, finger: str) -> Tensor:
        """``3`` contact centre of ``finger``."""
        return self.centers[self.fingers.index(finger)]

    def normal(self, finger: str) -> Tensor:
        """``3`` outward normal at the contact centre of ``finger``."""
        return self.normals[self.fingers.index(finger)]


class AddResult(NamedTuple):
    """What :meth:`ContactDatabase.add` did.

    Attributes:
        index: position of the new or merged patch in ``database.patches(grasp_type)``.
        merged: the patch was a near duplicate and was merged into a stored one.
        evicted: a patch was dropped to respect ``max_patches_per_type``.
    """

    index: int
    merged: bool
    evicted: bool


def _align_residual(a: Tensor, b: Tensor) -> float:
    """Largest point distance after the best rigid alignment of ``a`` onto ``b`` (k x 3)."""
    ma, mb = a.mean(0), b.mean(0)
    h = (a - ma).T @ (b - mb)
    u, _, vh = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vh.T @ u.T))
    dm = torch.diag(torch.tensor([1.0, 1.0, float(d) if d != 0 else 1.0], dtype=a.dtype))
    r = vh.T @ dm @ u.T
    return float(((a - ma) @ r.T + mb - b).norm(dim=1).max())


@dataclass
class ContactDatabase:
    """Per-grasp-type store of contact patches (D_contact of Algorithm 1).

    Example::

        db = ContactDatabase(radius=0.012)
        db.add(GraspType.PRECISION, obs.points, result.contacts.by_finger(), obs.object_pose)
        patches = db[GraspType.PRECISION]
        db.save("run/contacts.npz"); db2 = ContactDatabase.load("run/contacts.npz")

    Args:
        radius: object points within this distance of a finger's contact points form that
            finger's region (metres).
        merge_tolerance: near-duplicate threshold on aligned finger centres and normal tips.
        max_patches_per_type: cap on patches per grasp type.
        max_points_per_patch: larger patches are thinned by farthest-point sampling.
    """

    radius: float = 0.012
    merge_tolerance: float = 0.004
    max_patches_per_type: int = 64
    max_points_per_patch: int = 300
    _patches: dict[GraspType, list[ContactPatch]] = field(default_factory=dict, repr=False)
    _serial: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise InputError(f"ContactDatabase: expected radius > 0, got {self.radius}")
        if not self.merge_tolerance >= 0:
            raise InputError(
                f"ContactDatabase: expected merge_tolerance >= 0, got {self.merge_tolerance}"
            )
        if self.max_patches_per_type < 1 or self.max_points_per_patch < 3:
            raise InputError(
                "ContactDatabase: expected max_patches_per_type >= 1 and "
                f"max_points_per_patch >= 3, got {self.max_patches_per_type} and "
                f"{self.max_points_per_patch}"
            )

    # ------------------------------------------------------------------ access
    def patches(self, grasp_type: GraspType | int | str) -> tuple[ContactPatch, ...]:
        """The stored patches of one grasp type (empty tuple if none)."""
        return tuple(self._patches.get(GraspType.parse(grasp_type), ()))

    def __getitem__(self, grasp_type: GraspType | int | str) -> tuple[ContactPatch, ...]:
        return self.patches(grasp_type)

    @property
    def grasp_types(self) -> tuple[GraspType, ...]:
        """Grasp types with at least one patch."""
        return tuple(g for g in sorted(self._patches) if self._patches[g])

    def __len__(self) -> int:
        return sum(len(v) for v in self._patches.values())

    def __iter__(self) -> Iterator[ContactPatch]:
        for g in sorted(self._patches):
            yield from self._patches[g]

    # ------------------------------------------------------------------ growth
    def make_patch(
        self,
        grasp_type: GraspType | int | str,
        object_points: Any,
        finger_contacts: Mapping[str, Any],
        object_pose: Any | None = None,
        object_normals: Any | None = None,
        camera_position: Any | None = None,
    ) -> ContactPatch:
        """Builds a patch without storing it (see :meth:`add` for the arguments)."""
        g = GraspType.parse(grasp_type)
        pts = as_cloud(object_points, "object_points", min_points=3, dtype=torch.float64)
        pts = pts.cpu()
        names = [f for f in FINGERS if f in finger_contacts]
        unknown = set(finger_contacts) - set(FINGERS) - {"palm"}
        if unknown:
            raise InputError(
                f"finger_contacts: unknown finger name(s) {sorted(unknown)}; expected names "
                f"from {FINGERS} (a 'palm' entry is accepted and ignored)"
            )
        if not names:
            raise InputError(
                f"finger_contacts: expected contacts of at least one finger of {FINGERS}, got "
                f"{sorted(finger_contacts)}"
            )
        contacts = [
            as_cloud(finger_contacts[f], f"finger_contacts[{f!r}]", dtype=torch.float64).cpu()
            for f in names
        ]
        nrm = None
        if object_normals is not None:
            nrm = as_cloud(object_normals, "object_normals", dtype=torch.float64).cpu()
            if nrm.shape != pts.shape:
                raise ShapeError(
                    f"object_normals: expected shape {tuple(pts.shape)}, got {tuple(nrm.shape)}"
                )
            nrm = torch.nn.functional.normalize(nrm, dim=1)
        if object_pose is not None:
            r, t = pose_rotation_translation(object_pose)
            to_local = lambda x: (x - t) @ r  # noqa: E731  (R^T (x - t), row-wise)
            pts = to_local(pts)
            contacts = [to_local(c) for c in contacts]
            if nrm is not None:
                nrm = nrm @ r
            cam = None if camera_position is None else to_local(
                torch.as_tensor(camera_position, dtype=torch.float64).reshape(1, 3)
            )[0]
            frame = "object"
        else:
            cam = None if camera_position is None else torch.as_tensor(
                camera_position, dtype=torch.float64
            ).reshape(3)
            frame = "world"
        # nearest contact (over all fingers) of every object point
        dmin = []
        for c in contacts:
            d2, _ = knn(pts, c, 1)
            dmin.append(d2[:, 0])
        dall = torch.stack(dmin, dim=1)  # n x F
        best_d, label = dall.min(dim=1)
        keep = best_d <= self.radius**2
        sel_pts, sel_lab = pts[keep], label[keep]
        centers, normals = [], []
        centroid = pts.mean(0)
        for i, f in enumerate(names):
            region = sel_pts[sel_lab == i]
            if region.shape[0] < 3:
                raise PointCloudError(
                    f"finger {f!r}: expected at least 3 object points within radius "
                    f"{self.radius} of its contacts, got {region.shape[0]}; the contacts may "
                    f"lie off the observed cloud (check the frames) or the radius is too small"
                )
            ctr = contacts[i].mean(0)
            centers.append(ctr)
            if nrm is not None:
                n = nrm[keep][sel_lab == i].mean(0)
            else:
                cov = (region - region.mean(0)).T @ (region - region.mean(0))
                n = torch.linalg.eigh(cov)[1][:, 0]
                ref = (cam - ctr) if cam is not None else (ctr - centroid)
                if float(n @ ref) < 0:
                    n = -n
            normals.append(n / n.norm().clamp_min(1e-12))
        if sel_pts.shape[0] > self.max_points_per_patch:
            idx = _farthest_point_sample(sel_pts, self.max_points_per_patch)
            sel_pts, sel_lab = sel_pts[idx], sel_lab[idx]
        return ContactPatch(
            grasp_type=g,
            fingers=tuple(names),
            points=sel_pts.contiguous(),
            labels=sel_lab.to(torch.long).contiguous(),
            centers=torch.stack(centers),
            normals=torch.stack(normals),
            frame=frame,
        )

    def add(
        self,
        grasp_type: GraspType | int | str,
        object_points: Any,
        finger_contacts: Mapping[str, Any],
        object_pose: Any | None = None,
        object_normals: Any | None = None,
        camera_position: Any | None = None,
    ) -> AddResult:
        """Stores the contact surface of a successful grasp (or merges it into a duplicate).

        Args:
            grasp_type: the grasp type that succeeded.
            object_points: ``n x 3`` object cloud in the world frame (as observed).
            finger_contacts: finger name -> ``k_f x 3`` contact points (world frame), e.g.
                ``ContactSet.by_finger()`` (a ``"palm"`` entry is ignored).
            object_pose: ``7`` pose ``[x, y, z, qw, qx, qy, qz]`` or ``4 x 4`` matrix of the
                object; when given the patch is stored in the object's frame.
            object_normals: ``n x 3`` outward normals of ``object_points`` (else PCA).
            camera_position: ``3`` viewpoint used to orient PCA normals (else outwards from
                the cloud centroid).

        Returns:
            :class:`AddResult`.

        Raises:
            PointCloudError: a finger has fewer than 3 object points within ``radius``.
            InputError, ShapeError: bad names, poses or shapes.
        """
        new = self.make_patch(
            grasp_type, object_points, finger_contacts, object_pose, object_normals,
            camera_position,
        )
        lst = self._patches.setdefault(new.grasp_type, [])
        for i, old in enumerate(lst):
            if self.is_duplicate(old, new):
                lst[i] = ContactPatch(**{**old.__dict__, "count": old.count + 1})
                return AddResult(index=i, merged=True, evicted=False)
        evicted = False
        if len(lst) >= self.max_patches_per_type:
            worst = min(range(len(lst)), key=lambda i: (lst[i].count, lst[i].serial))
            del lst[worst]
            evicted = True
        self._serial += 1
        lst.append(ContactPatch(**{**new.__dict__, "serial": self._serial}))
        return AddResult(index=len(lst) - 1, merged=False, evicted=evicted)

    def is_duplicate(self, a: ContactPatch, b: ContactPatch) -> bool:
        """Whether two patches are near duplicates (same fingers, aligned centres/normals)."""
        if a.fingers != b.fingers or a.frame != b.frame:
            return False
        ka = torch.cat([a.centers, a.centers + self.radius * a.normals])
        kb = torch.cat([b.centers, b.centers + self.radius * b.normals])
        if len(a.fingers) == 1:
            # one centre and its normal carry no shape information once aligned: compare
            # them where they are stored
            return float((ka - kb).norm(dim=1).max()) <= self.merge_tolerance
        return _align_residual(kb, ka) <= self.merge_tolerance

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The database as named arrays (what :meth:`save` writes; :meth:`from_arrays` reads).

        The patches' arrays share memory with their tensors (patches are immutable).
        """
        arrays: dict[str, np.ndarray] = {}
        entries = []
        for i, p in enumerate(self):
            arrays[f"p{i}_points"] = p.points.cpu().numpy()
            arrays[f"p{i}_labels"] = p.labels.cpu().numpy()
            arrays[f"p{i}_centers"] = p.centers.cpu().numpy()
            arrays[f"p{i}_normals"] = p.normals.cpu().numpy()
            entries.append(
                {
                    "grasp_type": p.grasp_type.label,
                    "fingers": list(p.fingers),
                    "frame": p.frame,
                    "count": p.count,
                    "serial": p.serial,
                }
            )
        index = {
            "format": _FORMAT,
            "version": _VERSION,
            "radius": self.radius,
            "merge_tolerance": self.merge_tolerance,
            "max_patches_per_type": self.max_patches_per_type,
            "max_points_per_patch": self.max_points_per_patch,
            "serial": self._serial,
            "patches": entries,
        }
        arrays["index"] = np.frombuffer(json.dumps(index).encode("utf-8"), dtype=np.uint8)
        return arrays

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any], source: str = "arrays") -> ContactDatabase:
        """Rebuilds a database from :meth:`to_arrays` (copies: nothing is shared).

        Raises:
            RunStoreError: ``data`` is not a contact database (``source`` names it).
        """
        if "index" not in data:
            raise RunStoreError(f"ContactDatabase: {source} has no index entry")
        index = json.loads(bytes(np.asarray(data["index"])).decode("utf-8"))
        if index.get("format") != _FORMAT:
            raise RunStoreError(
                f"ContactDatabase: {source} is not a contact database "
                f"(format {index.get('format')!r})"
            )
        db = cls(
            radius=index["radius"],
            merge_tolerance=index["merge_tolerance"],
            max_patches_per_type=index["max_patches_per_type"],
            max_points_per_patch=index["max_points_per_patch"],
        )
        db._serial = int(index["serial"])
        for i, e in enumerate(index["patches"]):
            g = GraspType.parse(e["grasp_type"])
            patch = ContactPatch(
                grasp_type=g,
                fingers=tuple(e["fingers"]),
                points=torch.from_numpy(np.array(data[f"p{i}_points"])),
                labels=torch.from_numpy(np.array(data[f"p{i}_labels"])),
                centers=torch.from_numpy(np.array(data[f"p{i}_centers"])),
                normals=torch.from_numpy(np.array(data[f"p{i}_normals"])),
                frame=e["frame"],
                count=int(e["count"]),
                serial=int(e["serial"]),
            )
            db._patches.setdefault(g, []).append(patch)
        return db

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the database to one ``.npz`` file (atomically: temp file + rename)."""
        arrays = self.to_arrays()
        path = os.fspath(path)
        tmp = path + ".tmp.npz"
        try:
            np.savez(tmp, **arrays)
            os.replace(tmp, path)
        except OSError as exc:
            raise RunStoreError(
                f"ContactDatabase.save: cannot write {path!r} ({exc}); check that the "
                f"directory exists and is writable"
            ) from exc

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ContactDatabase:
        """Reads a database written by :meth:`save`."""
        path = os.fspath(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise RunStoreError(
                f"ContactDatabase.load: cannot read {path!r} ({exc}); expected a file "
                f"written by ContactDatabase.save"
            ) from exc
        with data:
            return cls.from_arrays({k: data[k] for k in data.files}, repr(path))


def _farthest_point_sample(points: Tensor, k: int) -> Tensor:
    """Indices of ``k`` points chosen by farthest-point sampling (deterministic)."""
    n = points.shape[0]
    sel = torch.empty(k, dtype=torch.long)
    d = torch.full((n,), float("inf"), dtype=points.dtype)
    cur = int(((points - points.mean(0)).norm(dim=1)).argmin())
    for i in range(k):
        sel[i] = cur
        d = torch.minimum(d, (points - points[cur]).square().sum(1))
        cur = int(d.argmax())
    return sel
