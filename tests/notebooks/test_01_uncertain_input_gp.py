"""Executes notebooks/01_uncertain_input_gp.ipynb at small sizes and checks what it printed."""

from __future__ import annotations

import re


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream":
                out.append(o.get("text", ""))
    return "".join(out)


def test_notebook_runs_and_moment_matching_agrees(run_notebook):
    nb = run_notebook("01_uncertain_input_gp.ipynb", HGRASP_NB_MC_SAMPLES="20000",
                      HGRASP_NB_N_TRAIN="15", HGRASP_NB_GRID="24")
    text = _text(nb)
    assert "Monte Carlo draws per input: 20000" in text
    m = re.search(r"SUMMARY max standardized error: 1-D ([0-9.]+), 2-D ([0-9.]+)", text)
    assert m, text[-2000:]
    # moment matching agrees with Monte Carlo within its standard error (5 SE over all checks)
    assert float(m.group(1)) < 5.0 and float(m.group(2)) < 5.0
    assert "UCB pick with uncertain inputs" in text
    assert "saved figure 01_uncertain_1d.png" in text
    assert "saved figure 01_uncertain_2d.png" in text
