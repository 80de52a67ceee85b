"""Notebook 03 makes a tiny run, loads it from its store, plots it and reads the recording."""

import pytest

pytest.importorskip("hgrasp_torch.sim")


@pytest.mark.slow
def test_review_a_run_notebook(run_notebook):
    nb = run_notebook("03_review_a_run.ipynb", timeout=900, HGRASP_NB_TRIALS=3,
                      HGRASP_NB_DEMOS=4)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert "3 trials" in text and "/metrics/R" in text and "/world/object/cloud" in text
