"""The candidate search split over processes gives what the same groups give in-process."""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import ConfigError, PointCloudError
from hgrasp_torch.perception.candidates import find_candidates_by_type
from hgrasp_torch.perception.database import ContactDatabase
from hgrasp_torch.perception.parallel import CandidateSearchPool, split_grasp_types

CENTRE = torch.tensor([0.0, 0.0, 0.03], dtype=torch.float64)
PINCHES = [
    ([1.0, 0.2, 0.3], [-0.2, -1.0, 0.5]), ([0.0, 1.0, 0.2], [0.3, -1.0, -0.2]),
    ([-1.0, 0.1, 0.0], [1.0, 0.3, 0.4]), ([0.5, 0.5, 1.0], [-0.5, -0.5, -0.4]),
    ([0.2, -1.0, 0.8], [-0.3, 1.0, -0.6]), ([-0.7, 0.7, 0.3], [0.7, -0.7, 0.1]),
]
TYPES = [GraspType.PRECISION, GraspType.POWER, GraspType.MEDIUM_WRAP]


def _database(shapes, layout) -> ContactDatabase:
    pts, nrm = shapes.blob(2500)
    db = ContactDatabase(radius=0.01, merge_tolerance=0.0)
    pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)

    def at(d):
        d = torch.nn.functional.normalize(torch.tensor(d, dtype=torch.float64), dim=0)
        return pts[(torch.nn.functional.normalize(pts - CENTRE, dim=1) @ d).argmax()]

    for g, (a, b) in layout:
        db.add(g, pts, {"thumb": at(a)[None], "index": at(b)[None]}, object_pose=pose,
               object_normals=nrm)
    return db


def _cloud(shapes, seed: int):
    pts, nrm = shapes.blob(1200 + 100 * seed)
    rot = shapes.yaw_matrix(0.4 * seed)
    return (pts - CENTRE) @ rot.T + CENTRE + 0.1, nrm @ rot.T


def _same(a, b) -> None:
    assert list(a) == list(b)
    for g in a:
        for field in ("contexts", "residuals", "patch_index", "rotation", "translation",
                      "region_masks", "seeds"):
            assert torch.equal(getattr(a[g], field), getattr(b[g], field)), (g, field)


@pytest.fixture
def db(shapes):
    layout = ([(GraspType.PRECISION, d) for d in PINCHES[:3]]
              + [(GraspType.POWER, d) for d in PINCHES[3:5]]
              + [(GraspType.MEDIUM_WRAP, d) for d in PINCHES[5:]])
    return _database(shapes, layout)


def test_split_is_balanced_and_covers_every_type_once(db):
    groups = split_grasp_types(db, TYPES, 2)
    assert sorted(t for g in groups for t in g) == sorted(TYPES)
    assert groups == [[GraspType.PRECISION], [GraspType.POWER, GraspType.MEDIUM_WRAP]]
    assert split_grasp_types(db, TYPES, 1) == [TYPES]
    assert split_grasp_types(db, TYPES, 5) == [[t] for t in TYPES]  # no empty groups
    with pytest.raises(ConfigError):
        split_grasp_types(db, TYPES, 0)


def test_workers_compute_what_this_process_computes(db, shapes):
    """Every group's result equals find_candidates_by_type on that group in this process
    (the oracle), whether a worker or this process ran it; a dead worker's group is then
    searched here with the same result; a failing search raises from the pool and leaves
    it in step."""
    kw = dict(normals=None, yaw_hypotheses=4, fingers=("thumb", "index"))
    with CandidateSearchPool(processes=2) as pool:
        deadline = time.monotonic() + 120
        while not pool.workers_alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pool.workers_alive == 1
        groups = split_grasp_types(db, TYPES, 2)
        for seed in range(3):
            pts, nrm = _cloud(shapes, seed)
            kw["normals"] = nrm
            got = pool.find(pts, db, 4, TYPES, seed=seed, **kw)
            want = {}
            for group in groups:
                want.update(find_candidates_by_type(
                    pts, db, 4, group, generator=torch.Generator().manual_seed(seed), **kw))
            _same(got, {t: want[t] for t in TYPES})
        with pytest.raises(PointCloudError):
            pool.find(pts[:5], db, 4, TYPES, seed=0, normals=nrm[:5])
        assert pool.workers_alive == 1  # still answering, pipes in step
        again = pool.find(pts, db, 4, TYPES, seed=2, **kw)
        _same(again, got)
        # the worker dies: its group is searched here, the same result, with a warning
        os.kill(pool._workers[0].proc.pid, signal.SIGKILL)
        pool._workers[0].proc.wait(timeout=10)
        with pytest.warns(UserWarning, match="died"):
            after = pool.find(pts, db, 4, TYPES, seed=2, **kw)
        _same(after, got)
        assert pool.workers_alive == 0


def test_processes_one_is_the_joint_search(db, shapes):
    pts, nrm = _cloud(shapes, 1)
    with CandidateSearchPool(processes=1) as pool:
        got = pool.find(pts, db, 4, TYPES, seed=5, normals=nrm)
    want = find_candidates_by_type(pts, db, 4, TYPES, generator=torch.Generator().manual_seed(5),
                                   normals=nrm)
    _same(got, want)
    with pytest.raises(ConfigError):
        CandidateSearchPool(processes=0)
