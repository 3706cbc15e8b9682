"""The notebooks run from top to bottom (so they cannot rot)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _execute(name: str, tmp_path: Path):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
                   ).execute()
    outputs = "".join(o.get("text", "") for cell in notebook.cells if cell.cell_type == "code"
                      for o in cell.get("outputs", []))
    images = [o for cell in notebook.cells for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
    return outputs, images


@pytest.mark.slow  # simulates, calibrates, reconstructs and evaluates in a fresh kernel: ~6 min
def test_walkthrough_notebook_executes(tmp_path):
    outputs, images = _execute("walkthrough.ipynb", tmp_path)
    assert "base pose error" in outputs and "converged" in outputs
    assert len(images) == 3


@pytest.mark.slow  # simulates, learns a basis and reconstructs with three bases: ~3 min
def test_learn_basis_notebook_executes(tmp_path):
    outputs, images = _execute("learn_basis.ipynb", tmp_path)
    assert "'method': 'bilevel'" in outputs and "tip errors computed for 25 held-out frames" in outputs
    assert len(images) == 2
