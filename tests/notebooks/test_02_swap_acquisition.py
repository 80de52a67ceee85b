"""Notebook 02 runs end to end at a small size (three short real runs, same scenes)."""

import pytest

pytest.importorskip("hgrasp_torch.sim")


@pytest.mark.slow
def test_swap_acquisition_notebook(run_notebook):
    nb = run_notebook("02_swap_acquisition.ipynb", timeout=900, HGRASP_NB_TRIALS=3,
                      HGRASP_NB_DEMOS=4, HGRASP_NB_CANDIDATES=3, HGRASP_NB_SEED=0)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    for label in ("UCB", "EI", "epsilon-greedy", "model-only UCB"):
        assert f"{label}: success" in text
    # the acquisition written in the notebook chose what the built-in UCB chose
    assert "MyUCB chose what the built-in UCB chose in all 3 trials: True" in text
    assert "<- chosen" in text
