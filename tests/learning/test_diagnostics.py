"""The run store's diagnostics, from hand-made trial records with known counts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType
from hgrasp_torch.learning.diagnostics import (
    calibration,
    format_diagnostics,
    format_seed_table,
    own_type_of,
    own_type_success,
    own_type_success_by_object,
    seed_table,
    selection_by_block,
    type_by_object,
    write_diagnostics_csv,
)
from hgrasp_torch.learning.records import TrialRecord

P, W, M = int(GraspType.PRECISION), int(GraspType.POWER), int(GraspType.MEDIUM_WRAP)


def _rec(i, obj, g, success, pred=math.nan, std=math.nan, ret=None, own=-1):
    r = 2.0 if success else 0.0
    return TrialRecord(trial=i, object=obj, grasp_type=g, success=success,
                       ret=r if ret is None else ret, pred_mean=pred, pred_std=std,
                       own_grasp_type=own)


def _run():
    # 10 trials: P1 (own precision) and W1 (own power), alternating; the first five choose
    # power everywhere, the last five the own type; trial 7 failed before selection
    recs = []
    for i in range(10):
        obj, own = ("P1", P) if i % 2 == 0 else ("W1", W)
        g = W if i < 5 else own
        if i == 7:
            recs.append(TrialRecord(trial=i, object=obj, own_grasp_type=own))
            continue
        recs.append(_rec(i, obj, g, success=(g == own and i != 9), own=own))
    return recs


def test_selection_blocks_count_own_type_choices():
    blocks = selection_by_block(_run(), block=5)
    assert [(b.start, b.stop) for b in blocks] == [(0, 5), (5, 10)]
    first, second = blocks
    assert (first.trials, first.own_chosen) == (5, 2)  # trials 1 and 3 are on W1
    assert first.chosen == {"power": 5}
    assert (second.trials, second.own_chosen) == (4, 4)  # trial 7 never selected
    assert second.chosen == {"precision": 2, "power": 2}
    assert first.success == 2 and second.success == 3 and second.total == 5
    assert first.own_rate == pytest.approx(0.4) and second.success_rate == pytest.approx(0.6)


def test_type_by_object_and_own_type_success():
    cells = {(c.object, c.grasp_type): c for c in type_by_object(_run())}
    assert (cells["P1", "power"].tries, cells["P1", "power"].successes) == (3, 0)
    assert not cells["P1", "power"].own and cells["P1", "precision"].own
    assert (cells["W1", "power"].tries, cells["W1", "power"].successes) == (4, 3)
    own = {(o.grasp_type, o.start): o for o in own_type_success(_run(), block=5)}
    assert (own["power", 0].successes, own["power", 0].tries) == (2, 2)
    assert (own["power", 5].successes, own["power", 5].tries) == (1, 2)  # trial 9 failed
    assert (own["precision", 5].successes, own["precision", 5].tries) == (2, 2)
    assert math.isnan(own["precision", 0].rate)


def test_own_type_success_by_object_splits_the_pooled_counts():
    by_obj = {(o.object, o.start): o for o in own_type_success_by_object(_run(), block=5)}
    assert set(by_obj) == {("P1", 0), ("W1", 0), ("P1", 5), ("W1", 5)}
    assert by_obj["P1", 0].tries == 0 and math.isnan(by_obj["P1", 0].rate)  # chose power
    assert (by_obj["W1", 0].successes, by_obj["W1", 0].tries) == (2, 2)
    assert (by_obj["P1", 5].successes, by_obj["P1", 5].tries) == (2, 2)
    assert (by_obj["W1", 5].successes, by_obj["W1", 5].tries) == (1, 2)  # 7 unselected, 9 failed
    assert by_obj["P1", 5].grasp_type == "precision" and by_obj["W1", 0].grasp_type == "power"
    # summed over a type's objects they are the pooled table
    pooled = {(o.grasp_type, o.start): o for o in own_type_success(_run(), block=5)}
    for (g, lo), o in pooled.items():
        parts = [b for b in by_obj.values() if b.grasp_type == g and b.start == lo]
        assert sum(b.tries for b in parts) == o.tries
        assert sum(b.successes for b in parts) == o.successes


def test_own_type_falls_back_to_the_object_table_for_old_stores():
    assert own_type_of(TrialRecord(trial=0, object="M2")) == M
    assert own_type_of(TrialRecord(trial=0, object="duck")) == -1
    assert own_type_of(TrialRecord(trial=0, object="duck", own_grasp_type=P)) == P


def test_calibration_bins_and_coverage():
    recs = [_rec(0, "P1", P, True, pred=2.0, std=1.0, ret=2.5),   # z = 0.5
            _rec(1, "P1", P, False, pred=0.2, std=0.1, ret=0.0),  # z = -2
            _rec(2, "P1", P, True, pred=2.2, std=0.1, ret=3.0),   # z = 8
            _rec(3, "P1", P, False)]                              # no prediction
    cal = calibration(recs)
    assert cal.count == 3
    assert cal.mean_abs_error == pytest.approx((0.5 + 0.2 + 0.8) / 3)
    assert cal.within_1sd == pytest.approx(1 / 3) and cal.within_2sd == pytest.approx(2 / 3)
    assert cal.mean_z == pytest.approx((0.5 - 2.0 + 8.0) / 3)
    bins = {(b.lo, b.hi): b for b in cal.bins}
    assert bins[(-math.inf, 0.5)].count == 1 and bins[(2.0, 3.0)].count == 2
    assert bins[(2.0, 3.0)].mean_observed == pytest.approx(2.75)
    assert bins[(2.0, 3.0)].success_rate == 1.0


def test_seed_table_and_text(tmp_path):
    def run(k):  # 400 trials, success on multiples of k, own type chosen in the last 100
        return [_rec(i, "P1", P if i >= 300 or i % 2 else W, i % k == 0, own=P)
                for i in range(400)]

    def with_collisions(recs, every):  # every failure at a multiple of ``every`` collided
        return [dataclasses.replace(r, outcome="collision")
                if not r.success and r.trial % every == 0 else r for r in recs]

    rows = seed_table({"a": run(2), "b": with_collisions(run(4), 10)})
    assert rows[0].first_50 == pytest.approx(25 / 50) and rows[1].last_100 == pytest.approx(0.25)
    assert rows[0].overall == pytest.approx(0.5) and rows[0].own_type_last_100 == 1.0
    # run b: trials 300-399 at multiples of 10 but not of 4 (310, 330, ...) collided
    expect = sum(1 for i in range(300, 400) if i % 10 == 0 and i % 4) / 100
    assert rows[0].collisions_last_100 == 0 and rows[1].collisions_last_100 == expect
    text = format_seed_table(rows)
    assert "mean of 2" in text and "37.5%" in text  # mean of 50 % and 25 % in the last 100
    assert "1-50" in text and "1-10" not in text
    assert "own type" in format_diagnostics(_run(), block=5)
    sel, own, _, by_object = write_diagnostics_csv({"x": _run()}, tmp_path, block=5)
    assert sel.read_text().count("\n") == 3 and own.is_file()
    import csv
    with open(by_object) as f:
        rows_obj = list(csv.DictReader(f))
    # one 10-trial block (twice the pooled block) per object
    assert {(r["object"], r["successes"], r["tries"]) for r in rows_obj} == {
        ("P1", "2", "2"), ("W1", "3", "4")}


def test_seed_table_of_short_runs_shows_the_first_and_last_ten():
    # a 30-trial refinement: successes 4 of the first 10, 1 of the last 10 (of 7 overall)
    wins = {0, 2, 5, 9, 12, 15, 27}
    rows = seed_table({"r": [_rec(i, "P1", P, i in wins) for i in range(30)],
                       "s": [_rec(i, "P1", P, False) for i in range(30)]})
    assert rows[0].first_10 == pytest.approx(0.4) and rows[0].last_10 == pytest.approx(0.1)
    assert rows[0].overall == pytest.approx(7 / 30) and math.isnan(rows[0].first_50)
    text = format_seed_table(rows)
    assert "1-10" in text and "last 10" in text and "nan" not in text
    assert "20.0%" in text  # the mean of 40 % and 0 % in trials 1-10


def test_success_by_object_and_type_counts_the_store(tmp_path):
    """The report's per-object and per-type table, against counts taken from the store."""
    from collections import Counter

    from hgrasp_torch.learning.diagnostics import success_by, write_diagnostics_csv
    from hgrasp_torch.learning.store import RunStore

    rng = np.random.default_rng(4)
    objects, outcomes = ["P1", "M2", "W1"], ["success", "slipped", "no_contact", "collision"]
    with RunStore.create(tmp_path / "run", "seed: 0\n") as store:
        for i in range(60):
            out = outcomes[int(rng.integers(4))]
            store.commit_trial(TrialRecord(trial=i, object=objects[int(rng.integers(3))],
                                           grasp_type=int(rng.integers(-1, 3)),
                                           success=out == "success", outcome=out), None)
        recs = store.trials()
    for key in ("object", "grasp_type"):
        rows = {g.name: g for g in success_by(recs, key)}
        name = (lambda r: r.object) if key == "object" else (
            lambda r: GraspType(r.grasp_type).label if r.grasp_type >= 0 else "none")
        assert sum(g.trials for g in rows.values()) == len(recs)
        for n, g in rows.items():
            mine = [r for r in recs if name(r) == n]
            assert g.trials == len(mine) and g.successes == sum(r.success for r in mine)
            assert g.outcomes == Counter(r.outcome for r in mine)
    by = write_diagnostics_csv({"run": recs}, tmp_path / "rep")[2]
    lines = by.read_text().splitlines()
    assert len(lines) == 1 + len(success_by(recs, "object")) + len(success_by(recs, "grasp_type"))


def test_collision_readback_counts_the_store(tmp_path):
    """The report's collision table, against counts taken from a store written here; trials
    without the readings (an older store's, a failed trial's) are left out."""
    from hgrasp_torch.learning.diagnostics import collision_readback, format_diagnostics
    from hgrasp_torch.learning.store import RunStore

    rng = np.random.default_rng(5)
    with RunStore.create(tmp_path / "run", "seed: 0\n") as store:
        for i in range(80):
            collided = bool(rng.random() < 0.3)
            cost = [0.0, 0.0, 3e-5, float("nan")][int(rng.integers(4))]
            clear = [-0.002, 0.003, 0.02, float("nan")][int(rng.integers(4))]
            out = "collision" if collided else ("success" if rng.random() < 0.7 else "slipped")
            store.commit_trial(TrialRecord(trial=i, object="M1", grasp_type=2, outcome=out,
                                           success=out == "success", collision_cost=cost,
                                           clearance=clear), None)
        recs = store.trials()
    rows = {c.reading: c for c in collision_readback(recs)}
    tests = {"chosen cost = 0": lambda r: r.collision_cost == 0,
             "chosen cost > 0": lambda r: r.collision_cost > 0,
             "clearance < 0": lambda r: r.clearance < 0,
             "clearance 0-5 mm": lambda r: 0 <= r.clearance < 0.005,
             "clearance >= 5 mm": lambda r: r.clearance >= 0.005}
    assert set(rows) == set(tests)
    for name, keep in tests.items():
        mine = [r for r in recs if keep(r)]  # NaN compares False: left out
        assert rows[name].trials == len(mine) > 0
        assert rows[name].collisions == sum(r.outcome == "collision" for r in mine)
        assert rows[name].successes == sum(r.success for r in mine)
    assert "collided" in format_diagnostics(recs)
    later = collision_readback(recs, start=40)
    assert sum(c.trials for c in later[:2]) == sum(
        1 for r in recs if r.trial >= 40 and not math.isnan(r.collision_cost))
    old = [dataclasses.replace(r, collision_cost=float("nan"), clearance=float("nan"))
           for r in recs]
    assert collision_readback(old) == () and "collided" not in format_diagnostics(old)
