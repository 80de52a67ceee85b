"""Execute the notebooks in ``notebooks/`` at small sizes.

A notebook reads its sizes from environment variables (``HGRASP_NB_*``) with defaults that
suit interactive use; the tests pass small ones so the whole suite stays fast.
"""

from __future__ import annotations

import os
import pathlib

import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[2] / "notebooks"


@pytest.fixture
def run_notebook(tmp_path, monkeypatch):
    """Returns ``run(name, timeout=600, **env) -> executed NotebookNode``.

    Cells run in ``tmp_path`` (so whatever a notebook writes stays out of the tree) with each
    keyword exported as an environment variable. A cell that raises fails the test with the
    notebook's traceback.
    """
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")

    def run(name: str, timeout: int = 600, **env: str):
        for key, value in env.items():
            monkeypatch.setenv(key, str(value))
        monkeypatch.setenv("MPLBACKEND", "Agg")
        monkeypatch.setenv("RERUN_ANALYTICS", "off")
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        client = nbclient.NotebookClient(
            nb, timeout=timeout, kernel_name="python3",
            resources={"metadata": {"path": str(tmp_path)}},
        )
        # The kernel must import the project from this checkout, wherever pytest runs.
        root = str(NOTEBOOKS.parent)
        monkeypatch.setenv("PYTHONPATH", root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        client.execute()
        return nb

    return run
