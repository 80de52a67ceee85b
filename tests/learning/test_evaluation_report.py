"""The evaluation table: rows built from synthetic trial records, checked against counts and
distances computed here independently (brute-force nearest neighbours), its text and JSON."""

from __future__ import annotations

import json
import math
import pathlib
from collections import Counter

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType, Outcome
from hgrasp_torch.exceptions import InputError
from hgrasp_torch.learning.evaluation import (
    OFF_CLOUD_DISTANCE,
    EvalResult,
    EvalRow,
    finger_cloud_distances,
    object_set_label,
)
from hgrasp_torch.learning.records import TrialRecord

P, W, M = int(GraspType.PRECISION), int(GraspType.POWER), int(GraspType.MEDIUM_WRAP)


def _cloud(rng: np.random.Generator, centre: np.ndarray, n: int = 300) -> np.ndarray:
    """Points on a sphere of radius 3 cm around ``centre`` (the visible upper half)."""
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2])
    return centre + 0.03 * v / np.linalg.norm(v, axis=1, keepdims=True)


def _context(points: np.ndarray) -> tuple[float, ...]:
    """A 2-finger world context with these positions and arbitrary unit normals."""
    out = []
    for x in points:
        out.extend([*x, 0.0, 0.0, 1.0])
    return tuple(float(v) for v in out)


def _brute_distances(context, cloud) -> np.ndarray:
    pos = np.asarray(context, float).reshape(-1, 6)[:, :3]
    return np.sqrt(((pos[:, None, :] - cloud[None, :, :]) ** 2).sum(-1)).min(1)


@pytest.fixture
def trials():
    """Object "mug": 4 poses, object "ball_long_name": 2 poses, with their clouds and the
    world contexts of all of each trial's candidates (the chosen one first)."""
    rng = np.random.default_rng(7)
    recs, clouds, cands = [], [], []

    centre = np.array([0.6, 0.0, 0.05])

    def fingers_at(cloud, offsets):  # fingers at cloud points, moved out along the normal
        base = cloud[rng.choice(len(cloud), 2, replace=False)]
        out = (base - centre) / np.linalg.norm(base - centre, axis=1, keepdims=True)
        return _context(base + np.asarray(offsets)[:, None] * out)

    def add(obj, outcome, g, cand, finger_offsets, failed_phase="", others=()):
        cloud = _cloud(rng, centre)
        ctx = None if finger_offsets is None else fingers_at(cloud, finger_offsets)
        recs.append(TrialRecord(
            trial=len(recs), object=obj, grasp_type=g, context_world=ctx,
            success=outcome == Outcome.SUCCESS.value, outcome=outcome,
            failed_phase=failed_phase, num_candidates=len(cand), candidate_types=tuple(cand)))
        clouds.append(cloud)
        rows = [] if ctx is None else [ctx] + [fingers_at(cloud, o) for o in others]
        cands.append(np.asarray(rows, dtype=np.float64).reshape(len(rows), 12))

    # a finger moved out by d along the sphere's normal is exactly d from the cloud
    add("mug", "success", P, [P, P, W], [0.001, 0.002], others=[(0.03, 0.0)])
    add("mug", "slipped", W, [W, W, W, M], [0.0, 0.009],  # the chosen one off the cloud,
        others=[(0.001, 0.003)])                           # another one on it
    add("mug", "error", -1, [], None, failed_phase="perception")
    add("mug", "collision", P, [P], [0.02, 0.0], others=[(0.006, 0.007)])  # all off
    add("ball_long_name", "unreachable", M, [M, M], [0.003, 0.0049])
    add("ball_long_name", "no_contact", P, [P, M], [0.0005, 0.0], others=[(0.01, 0.0)])
    return recs, clouds, cands


def test_finger_distances_match_brute_force(trials):
    recs, clouds, _ = trials
    for r, c in zip(recs, clouds, strict=True):
        if r.context_world is None:
            continue
        np.testing.assert_allclose(finger_cloud_distances(r.context_world, c),
                                   _brute_distances(r.context_world, c), atol=1e-12)
    with pytest.raises(InputError):
        finger_cloud_distances((0.0,) * 7, clouds[0])
    with pytest.raises(InputError):
        finger_cloud_distances((0.0,) * 12, np.zeros((0, 3)))


def test_rows_count_outcomes_offers_and_off_cloud_fingers(trials):
    recs, clouds, cands = trials
    for name, sel in (("mug", slice(0, 4)), ("ball_long_name", slice(4, 6))):
        rr, cc, kk = recs[sel], clouds[sel], cands[sel]
        row = EvalRow.from_records(name, rr, cc, candidate_contexts=kk)
        assert row.object == name and row.trials == len(rr)
        assert row.successes == sum(r.outcome == "success" for r in rr)
        counts = Counter(r.outcome for r in rr)
        assert {k: v for k, v in row.outcome_counts.items() if v} == dict(counts)
        assert set(row.outcome_counts) >= {o.value for o in Outcome}
        for g in GraspType:
            assert row.offered[g.label] == sum(int(g) in r.candidate_types for r in rr)
            assert row.mean_candidates[g.label] == pytest.approx(
                np.mean([list(r.candidate_types).count(int(g)) for r in rr]))
        assert row.no_candidates == sum(r.failed_phase == "perception" for r in rr)
        chosen = [GraspType(r.grasp_type).label if r.grasp_type >= 0 else "none" for r in rr]
        assert row.chosen_counts == dict(Counter(chosen))
        brute = [_brute_distances(r.context_world, c) for r, c in zip(rr, cc, strict=True)
                 if r.context_world is not None]
        assert row.measured == len(brute)
        assert row.mean_finger_distance == pytest.approx(np.mean(np.concatenate(brute)))
        assert row.off_cloud == sum(d.max() > OFF_CLOUD_DISTANCE for d in brute)
        # every candidate: the smallest farthest-finger distance, brute force
        best = [min(_brute_distances(c, cl).max() for c in k) if len(k) else math.nan
                for k, cl in zip(kk, cc, strict=True)]
        np.testing.assert_allclose(row.best_candidate_distances, best, atol=1e-12)
        assert row.candidates_measured == sum(len(k) > 0 for k in kk)
        assert row.all_off_cloud == sum(b > OFF_CLOUD_DISTANCE for b in best if b == b)
    # the fixture's numbers, so the comparisons above are not all zeros
    mug = EvalRow.from_records("mug", recs[:4], clouds[:4], candidate_contexts=cands[:4])
    assert mug.no_candidates == 1 and mug.measured == 3 and mug.off_cloud == 2
    assert mug.candidates_measured == 3 and mug.all_off_cloud == 1  # the collision trial
    np.testing.assert_allclose(mug.best_candidate_distances, [0.002, 0.003, np.nan, 0.007],
                               atol=1e-12)
    assert mug.offered == {"precision": 2, "power": 2, "medium_wrap": 1}
    assert mug.mean_candidates["power"] == pytest.approx(4 / 4)
    assert mug.mean_finger_distance == pytest.approx((0.001 + 0.002 + 0.009 + 0.02) / 6)
    ball = EvalRow.from_records("ball_long_name", recs[4:], clouds[4:],
                                candidate_contexts=cands[4:])
    assert ball.off_cloud == 0 and ball.measured == 2  # 4.9 mm is on the cloud
    assert ball.all_off_cloud == 0 and ball.candidates_measured == 2


def test_rows_without_clouds_measure_nothing(trials):
    recs, _, cands = trials
    row = EvalRow.from_records("mug", recs[:4], candidate_contexts=cands[:4])
    assert row.measured == 0 and row.off_cloud == 0 and math.isnan(row.mean_finger_distance)
    assert row.candidates_measured == 0 and row.all_off_cloud == 0
    with pytest.raises(InputError):
        EvalRow.from_records("mug", recs[:4], [None])
    with pytest.raises(InputError):
        EvalRow.from_records("mug", recs[:4], candidate_contexts=cands[:3])


def _result(trials) -> EvalResult:
    recs, clouds, cands = trials
    rows = (EvalRow.from_records("mug", recs[:4], clouds[:4], candidate_contexts=cands[:4]),
            EvalRow.from_records("ball_long_name", recs[4:], clouds[4:],
                                 candidate_contexts=cands[4:]))
    return EvalResult(pathlib.Path("/tmp/run"), rows, tuple(recs), "unseen")


def test_format_has_every_object_in_each_table_and_fits_100_columns(trials):
    res = _result(trials)
    text = res.format()
    lines = text.splitlines()
    assert max(len(ln) for ln in lines) <= 100, text
    for row in res.rows:
        obj_lines = [ln for ln in lines if ln.startswith(row.object + " ")]
        assert len(obj_lines) == 3, text  # outcomes, grasp types, candidate quality
        assert f"{row.successes}/{row.trials}" in obj_lines[0]
        assert obj_lines[2].split()[2] == f"{row.all_off_cloud}/{row.candidates_measured}"
        assert obj_lines[2].split()[-1] == f"{row.off_cloud}/{row.measured}"
    header = next(ln for ln in lines if ln.startswith("object") and "success" in ln)
    for o in ("slipped", "collision", "unreachable", "no_contact", "error"):
        assert o in header
    assert "physics_blowup" not in header  # no trial ended so
    overall = next(ln for ln in lines if ln.startswith("overall"))
    assert "1/6" in overall and "90%" in overall
    mug = [ln for ln in lines if ln.startswith("mug ")]
    assert mug[0].split()[1:3] == ["1/4", "25.0%"]
    # one trial without any candidate, one with every candidate off the cloud, two of three
    # chosen candidates off it, mean distance (1 + 2 + 0 + 9 + 20 + 0) / 6 mm
    assert mug[2].split() == ["mug", "1/4", "1/3", "5.3", "mm", "2/3"]


def test_format_stays_within_100_columns_with_every_outcome_and_a_long_name():
    outcomes = tuple(o.value for o in Outcome)
    recs = [TrialRecord(trial=i, object="a_very_long_object_file_name_from_a_user", grasp_type=P,
                        outcome=o, success=o == "success", candidate_types=(P, W, M))
            for i, o in enumerate(outcomes)]
    row = EvalRow.from_records("x", recs)
    text = EvalResult(pathlib.Path("r"), (row,), tuple(recs)).format()
    assert max(len(ln) for ln in text.splitlines()) <= 100, text
    header = next(ln for ln in text.splitlines() if ln.startswith("object") and "rate" in ln)
    assert all(o in header for o in outcomes)
    line = next(ln for ln in text.splitlines() if ln.startswith("a_very_long"))
    assert line.split()[1:] == ["1/7", "14.3%"] + ["1"] * (len(outcomes) - 1)


def test_json_round_trip(trials):
    res = _result(trials)
    data = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    back = EvalResult.from_dict(data)
    assert back.rows == res.rows
    assert back.format() == res.format()
    assert data["successes"] == 1 and data["trials"] == 6
    assert [t["outcome"] for t in data["trial_records"]] == [r.outcome for r in res.records]
    assert data["rows"][0]["off_cloud"] == res.rows[0].off_cloud
    assert data["rows"][0]["all_off_cloud"] == res.rows[0].all_off_cloud == 1
    assert data["rows"][0]["best_candidate_distances"][2] is None  # NaN: no candidate
    with pytest.raises(InputError):
        EvalResult.from_dict({"rows": [{"object": "x"}], "run_dir": "r"})


def test_object_set_labels():
    assert object_set_label("unseen") == "unseen"
    assert object_set_label(("/a/b/duck_vhacd.urdf",)) == "duck_vhacd"
    assert object_set_label(("/a/x.urdf", "/a/y.obj")) == "custom"


# ---------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run of one trial after six scripted demonstrations (seconds, not minutes)."""
    pytest.importorskip("pybullet")
    from hgrasp_torch.cli import main as hgrasp

    run = tmp_path_factory.mktemp("eval") / "tiny"
    assert hgrasp(["learn", "--out", str(run), "--trials", "1", "--set", "demos.per_type=2",
                   "--set", "demos.candidates=2", "--no-progress", "--no-rerun"]) == 0
    return run


@pytest.mark.slow
def test_eval_writes_sheet_recording_and_json(tiny_run, tmp_path, capsys):
    import matplotlib.image as mpimg
    import pybullet_data

    from hgrasp_torch.cli import main as hgrasp
    from hgrasp_torch.viz.readback import read_recording

    data = pybullet_data.getDataPath()
    objs = [f"{data}/duck_vhacd.urdf", f"{data}/sphere_small.urdf"]
    out_json = tmp_path / "eval.json"
    argv = ["eval", str(tiny_run), "--poses", "1", "--sheet", "--rerun", "--json", str(out_json)]
    for o in objs:
        argv += ["--object", o]
    assert hgrasp(argv) == 0
    text = capsys.readouterr().out
    for name in ("duck_vhacd", "sphere_small"):  # one line in each of the four tables
        assert sum(ln.startswith(name + " ") for ln in text.splitlines()) == 4, text

    sheet = tiny_run / "eval_custom_contact_sheet.png"
    rrd = tiny_run / "eval_custom.rrd"
    assert f"wrote {sheet}, {rrd}, {out_json}" in text
    img = mpimg.imread(sheet)[..., :3]
    # one column of 320 x 240 pictures under 36-pixel captions, two rows, a title band
    h, w = img.shape[:2]
    title_h = h - 2 * (240 + 36)
    assert w == 320 and 0 < title_h < 100
    tiles = [img[title_h + r * 276 + 36: title_h + (r + 1) * 276] for r in range(2)]
    for t in tiles:
        assert t.shape[:2] == (240, 320) and t.std() > 0.05  # a rendered scene, not blank
    assert np.abs(tiles[0] - tiles[1]).mean() > 0.01  # two different scenes

    result = json.loads(out_json.read_text())
    assert [r["object"] for r in result["rows"]] == ["duck_vhacd", "sphere_small"]
    # each caption is green for a success and red otherwise, as the trial ended
    from hgrasp_torch.viz.contact_sheet import FAILURE_COLOR, SUCCESS_COLOR

    for r, trial in enumerate(result["trial_records"]):
        cap = img[title_h + r * 276: title_h + r * 276 + 36]
        near = [int(np.count_nonzero(np.abs(cap - np.asarray(col)).max(-1) < 0.12))
                for col in (SUCCESS_COLOR, FAILURE_COLOR)]
        green, red = near if trial["success"] else near[::-1]
        assert green > 20 and red == 0, (trial["outcome"], near)
    assert result["contact_sheet"] == str(sheet) and result["recording"] == str(rrd)
    rets = [t["ret"] for t in result["trial_records"]]
    logged = read_recording([rrd]).values("/metrics/R", "Scalars:scalars")
    assert [t for t, _ in logged] == [0, 1]
    assert np.allclose([v[0] for _, v in logged], rets)


@pytest.mark.slow
def test_eval_refuses_a_directory_as_the_sheet(tiny_run, tmp_path, capsys):
    from hgrasp_torch.cli import main as hgrasp

    code = hgrasp(["eval", str(tiny_run), "--poses", "1", "--contact-sheet", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is a directory" in err[0], err
    assert not list(tmp_path.iterdir())  # nothing written


def test_policy_context_fit_against_the_features_own_values():
    """The largest feature is what the policy's own features give at the context (their
    non-bias entries); the distance is the nearest training context by brute force."""
    import torch

    from hgrasp_torch.learning.evaluation import policy_context_fit
    from hgrasp_torch.policies.features import SquaredExponentialFeatures

    rng = np.random.default_rng(4)
    train = rng.normal(size=(40, 5))
    feats = SquaredExponentialFeatures.from_data(torch.tensor(train), num_centres=8,
                                                 generator=torch.Generator().manual_seed(0))
    h = feats.bandwidths.numpy()
    for s in (train[3], train[3] + 0.1 * h, rng.normal(size=5) * 10):
        dist, act = policy_context_fit(feats, train, s)
        phi = feats(torch.tensor(s).reshape(1, -1))[0, 1:].numpy()
        assert math.isclose(act, phi.max(), rel_tol=1e-12, abs_tol=1e-300)
        brute = min(math.sqrt(sum(((s[k] - t[k]) / h[k]) ** 2 for k in range(5)))
                    for t in train)
        assert math.isclose(dist, brute, rel_tol=1e-12, abs_tol=1e-12)
    assert policy_context_fit(feats, train, train[3])[0] == 0.0
    far = policy_context_fit(feats, train, rng.normal(size=5) * 100)
    assert far[1] < 1e-6 and far[0] > 10
    with pytest.raises(InputError):
        policy_context_fit(feats, train, np.zeros(4))


def test_context_fit_in_rows_text_and_json(trials):
    res = _result(trials)
    fit = [(0.5, 0.9), (2.0, 0.1), (math.nan, math.nan)]
    row = EvalRow.from_records("x", list(res.records[:3]), context_fit=fit)
    assert row.median_context_distance == 1.25 and row.median_feature_activation == 0.5
    back = EvalRow.from_dict(json.loads(json.dumps(row.to_dict(), allow_nan=False)))
    assert back.context_distances[:2] == (0.5, 2.0) and math.isnan(back.context_distances[2])
    text = EvalResult(pathlib.Path("r"), (row,), ()).format()
    assert "largest feature" in text and "1.25" in text
    with pytest.raises(InputError, match="context_fit"):
        EvalRow.from_records("x", list(res.records[:3]), context_fit=fit[:2])
