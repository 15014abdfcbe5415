"""Experiment workflows of the thesis' Chapter 4, on top of `kippo.training.train`:

- `compare`  PPO vs KIPPO (vs RPO / KIRPO) over seeds: Table 4.3 and Figure 4.2
- `ablate`   KIPPO's loss subsets: Table 4.7
- `grid`     latent dimension / prediction horizon: Tables 4.5 and 4.6
- `sweep`    the Table 4.8 search on Ray Tune, resumable, one results row per trial and env
- `analyze`  Section 4.3: random-forest importance, box plots, contour plots (Figures 4.3-4.23)

Every command writes into one directory and can be re-run to continue: finished runs are
skipped, interrupted ones resumed from their checkpoints (`runner.run_batch`).
"""
