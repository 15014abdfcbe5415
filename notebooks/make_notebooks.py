"""Writes the notebooks from this one readable source (cells as plain strings), without outputs.
Run `uv run python notebooks/make_notebooks.py` after editing; git stores the .ipynb files stripped."""

from __future__ import annotations

import os
import sys

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS: dict[str, list[tuple[str, str]]] = {}


def notebook(name: str, cells: list[tuple[str, str]]) -> None:
    NOTEBOOKS[name] = cells


notebook("01_quickstart.ipynb", [
    ("md", """# 01 · Quickstart: train KIPPO from Python

This notebook trains a short KIPPO run on `InvertedPendulum-v4` from Python (no shell), evaluates
the checkpoint with its frozen observation statistics, and plots the run's metrics.

`RUN_DIR` is the one input. If it already holds a checkpoint the notebook reuses it; otherwise it
trains one (about a minute on 2 CPU cores with the default budget)."""),
    ("code", """import os
RUN_DIR = os.environ.get("KIPPO_NB_RUN_DIR", "runs/notebook_quickstart")
TOTAL_TIMESTEPS = int(os.environ.get("KIPPO_NB_STEPS", "20480"))  # 10 iterations of 2048 steps"""),
    ("code", """from kippo.config import TrainConfig
from kippo.trainer import train
from kippo import checkpoint

if not os.path.exists(checkpoint.checkpoint_path(RUN_DIR)):
    small = TOTAL_TIMESTEPS < 2048  # the test suite runs this notebook on a tiny budget
    cfg = TrainConfig(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=TOTAL_TIMESTEPS,
                      run_dir=RUN_DIR, progress=False,
                      **(dict(num_steps=64, num_minibatches=4, update_epochs=2) if small else {}))
    results = train(cfg)
    print(f"trained: final EWMA {results[0].final_ewma:.1f}, CTE {results[0].cte:.4f}")
print("checkpoint:", checkpoint.checkpoint_path(RUN_DIR))"""),
    ("md", """## Evaluate

`evaluate` replays the policy with the observation statistics saved in the checkpoint, frozen
(rebuilding fresh statistics, as CleanRL's evaluation does, shows the policy differently scaled
inputs). Deterministic: the mean action."""),
    ("code", """from kippo.evaluate import evaluate
returns = evaluate(RUN_DIR, episodes=3, seed=0)
print(f"evaluation return: mean {returns.mean():.1f}, std {returns.std():.1f}")"""),
    ("md", """## Metrics

`metrics.csv` has one row per iteration. The EWMA weights each new episodic return by 0.05; the
CTE (thesis Eq. 4.2) measures how well the latent model predicts the next H normalised
observations. A falling CTE means the linear latent model is learning the dynamics."""),
    ("code", """import matplotlib.pyplot as plt
from kippo.metrics import read_metrics

m = read_metrics(RUN_DIR)
fig, ax = plt.subplots(1, 3, figsize=(13, 3.2))
ax[0].plot(m.global_step, m.ewma_return); ax[0].set_title("EWMA return")
ax[1].plot(m.global_step, m.cte); ax[1].set_title("CTE (normalised obs)")
ax[2].semilogy(m.global_step, m.pred_state_loss, label="state pred.")
ax[2].semilogy(m.global_step, m.rec_loss, label="reconstruction"); ax[2].legend(); ax[2].set_title("representation losses")
for a in ax: a.set_xlabel("global step")
plt.tight_layout(); plt.show()
m.tail()"""),
])


def build(name: str) -> nbformat.NotebookNode:
    cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in NOTEBOOKS[name]]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


if __name__ == "__main__":
    names = sys.argv[1:] or list(NOTEBOOKS)
    for name in names:
        nbformat.write(build(name), os.path.join(HERE, name))
        print("wrote", os.path.join(HERE, name))
