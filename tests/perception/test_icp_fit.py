"""ICP's rigid fits: the closed-form (polar) Kabsch against an SVD oracle."""

from __future__ import annotations

import importlib

import torch


def test_closed_form_kabsch_matches_an_svd_oracle(monkeypatch, kabsch):
    """The polar (Newton) Kabsch equals SVD Kabsch on random rotations with noise, thin
    patches, reflections and planar / collinear point sets; only the reflected and
    degenerate rows fall back to the SVD."""
    icp_fit = importlib.import_module("hgrasp_torch.perception.icp_fit")
    s, rot, noise, unique = kabsch.s, kabsch.rotation, kabsch.noise, kabsch.unique
    b = s.shape[0]

    svd_rows = []
    real_svd = icp_fit._kabsch_svd
    monkeypatch.setattr(icp_fit, "_kabsch_svd", lambda a: (svd_rows.append(a.shape[0]),
                                                             real_svd(a))[1])
    r = icp_fit.kabsch_rotation(s)
    want = kabsch.oracle(s)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(r.transpose(1, 2) @ r, eye.expand(b, 3, 3), atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(b, dtype=torch.float64), atol=1e-10)
    # the objective trace(R S) is the oracle's maximum everywhere (collinear sets leave R
    # free about their axis), and R itself is the oracle's where it is unique
    obj = lambda q: (q * s.transpose(1, 2)).sum((1, 2))  # noqa: E731
    assert torch.allclose(obj(r), obj(want), rtol=1e-10, atol=1e-12)
    assert torch.allclose(r[unique], want[unique], atol=1e-9)
    # the noise-free, proper rows recover the rotation itself
    clean = (noise == 0) & ~kabsch.reflected & unique
    assert torch.allclose(r[clean], rot[clean], atol=1e-9)
    # the closed form served every row with a clearly positive det S (more than 240 here);
    # planar, collinear and mirrored ones (and thin noisy ones, where the noise makes the
    # fit improper) went to the SVD
    fallback = torch.linalg.det(s) <= 1e-6 * torch.linalg.matrix_norm(s) ** 3
    assert bool(fallback[200:340].all()) and int((~fallback).sum()) > 240
    assert svd_rows == [int(fallback.sum())]
