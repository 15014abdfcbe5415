"""The notebooks are the tutorial: they run top to bottom on small inputs and never rot."""

import json
import os

import nbformat
import pytest
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))
NB_DIR = os.path.join(os.path.dirname(HERE), "notebooks")
NOTEBOOKS = sorted(f for f in os.listdir(NB_DIR) if f.endswith(".ipynb"))


def execute(name: str, tmp_path, env: dict) -> nbformat.NotebookNode:
    nb = nbformat.read(os.path.join(NB_DIR, name), as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits the environment
    try:
        NotebookClient(nb, timeout=900, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return nb


def outputs_text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            out.append(o.get("text", "") or json.dumps(o.get("data", {}).get("text/plain", "")))
    return "\n".join(out)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebooks_are_stored_without_outputs(name):
    nb = nbformat.read(os.path.join(NB_DIR, name), as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{name}: strip outputs before committing"


def test_quickstart_notebook_runs(tmp_path):
    nb = execute("01_quickstart.ipynb", tmp_path, {"KIPPO_NB_RUN_DIR": str(tmp_path / "run"), "KIPPO_NB_STEPS": "128"})
    text = outputs_text(nb)
    assert "evaluation return: mean" in text
    assert os.path.exists(tmp_path / "run" / "checkpoints" / "latest.pt")
