"""Contexts from demonstrations: Algorithm 1 on each demonstration's own cloud, and the
demonstrated grasp in each candidate's frame (on the learner tests' toy environment)."""

from __future__ import annotations

import pathlib
import sys

import pytest
import torch

from hgrasp_torch.learning.config import load_config
from hgrasp_torch.learning.learner import HierarchicalLearner
from hgrasp_torch.perception import ContactDatabase
from hgrasp_torch.perception.contexts import perceive_demonstrations
from hgrasp_torch.perception.frames import make_frames

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "learning"))
from toy_env import ToyEnvironment, toy_demonstrations  # noqa: E402

CFG = load_config(None, ["perception.num_candidates=3", "trials=6", "record.rerun=false",
                         "demos.per_type=4", "policy.window=10"])


@pytest.fixture(scope="module")
def demos():
    return toy_demonstrations(ToyEnvironment(), per_type=4, seed=1)


@pytest.mark.parametrize("frame", ["translation", "object"])
def test_perceived_demonstrations_are_the_same_grasp_in_each_candidates_frame(demos, frame):
    cfg = load_config(None, ["perception.num_candidates=3", "demos.per_type=4",
                             "demos.candidates=4", f"perception.frame={frame}"])
    learner, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    db: ContactDatabase = learner.database
    pc = cfg.perception
    seen = perceive_demonstrations(demos, db, cfg.demos.candidates, fingers=pc.fingers,
                                   frame=pc.frame, descriptors=pc.descriptors,
                                   screen_keep=pc.screen_keep, seed=7)
    assert set(seen) == {int(d.grasp_type) for d in demos}
    n = 0
    for g, per_demo in seen.items():
        for k, examples in per_demo.items():
            demo = demos[k]
            assert int(demo.grasp_type) == g and 1 <= len(examples) <= 4
            for s_local, th_local, ret, ok in examples:
                cloud = torch.as_tensor(demo.observation.points, dtype=torch.float64)
                if frame == "translation":  # origin under the thumb-index centre
                    nf = 6 * len(cfg.perception.fingers)  # the contact features of s
                    f = make_frames(s_local[:nf].reshape(1, -1), cfg.perception.fingers, frame)
                    assert torch.allclose(f.origin[..., :2],
                                          torch.zeros(2, dtype=torch.float64), atol=1e-12)
                assert ret == demo.result.ret and ok == demo.result.success
                # the same world-frame grasp: the frame only translates, so the grasp-to-via
                # offset and the orientation are the demonstration's
                theta = torch.as_tensor(demo.theta, dtype=torch.float64)
                assert torch.allclose(th_local[:3] - th_local[3:6], theta[:3] - theta[3:6],
                                      atol=1e-12)
                assert torch.allclose(th_local[6:], theta[6:], atol=1e-12)
                # and the frame's origin puts the candidate's contacts on the demo's cloud
                origin = theta[:3] - th_local[:3]
                if frame == "object":  # origin under the cloud's centroid, for all
                    assert torch.allclose(origin[:2], cloud[:, :2].mean(0), atol=1e-12)
                    assert abs(float(origin[2])) < 1e-12
                for sl in (slice(0, 3), slice(6, 9)):
                    gap = (cloud - (s_local[sl] + origin)).norm(dim=1).min()
                    assert gap < 0.01, gap
                n += 1
    assert n > len(demos)
