"""Writes the notebooks from this one readable source (cells as plain strings), without outputs.
Run `uv run python notebooks/make_notebooks.py` after editing; git stores the .ipynb files stripped."""

from __future__ import annotations

import hashlib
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
    ("code", """import kippo
from kippo import checkpoint

if not os.path.exists(checkpoint.checkpoint_path(RUN_DIR)):
    small = TOTAL_TIMESTEPS < 2048  # the test suite runs this notebook on a tiny budget
    # kippo.train takes the options of `kippo train --help` by name and returns one result per seed
    results = kippo.train(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=TOTAL_TIMESTEPS,
                          run_dir=RUN_DIR, progress=False,
                          **(dict(num_steps=64, num_minibatches=4, update_epochs=2) if small else {}))
    print(f"trained: final EWMA {results[0].final_ewma:.1f}, CTE {results[0].cte:.4f}")
print("checkpoint:", checkpoint.checkpoint_path(RUN_DIR))"""),
    ("md", """## Evaluate

`evaluate` replays the policy with the observation statistics saved in the checkpoint, frozen
(rebuilding fresh statistics, as CleanRL's evaluation does, shows the policy differently scaled
inputs). Deterministic: the mean action."""),
    ("code", """from kippo.agent.evaluate import evaluate
returns = evaluate(RUN_DIR, episodes=3, seed=0)
print(f"evaluation return: mean {returns.mean():.1f}, std {returns.std():.1f}")"""),
    ("md", """## The policy in your own loop

`kippo.load_policy` (a run directory, a checkpoint, or a `zoo:` name) gives the policy as
Stable-Baselines3 users know it: `action, _ = policy.predict(obs)` for one raw observation or a
batch, with the statistics frozen. `kippo export RUN --onnx policy.onnx` writes the same policy for
onnxruntime (README, "Using an agent outside kippo")."""),
    ("code", """import gymnasium as gym
policy = kippo.load_policy(RUN_DIR)
env = gym.make(policy.env_id)
obs, _ = env.reset(seed=0)
total, done = 0.0, False
while not done:
    action, _ = policy.predict(obs, deterministic=True)
    obs, reward, terminated, truncated, _ = env.step(action)
    total, done = total + reward, terminated or truncated
print(f"{policy}: return {total:.1f} (evaluate's first episode: {returns[0]:.1f})")"""),
    ("md", """## Metrics

`metrics.csv` has one row per iteration. The EWMA weights each new episodic return by 0.05; the
CTE (thesis Eq. 4.2) measures how well the latent model predicts the next H normalised
observations. A falling CTE means the linear latent model is learning the dynamics."""),
    ("code", """import matplotlib.pyplot as plt
from kippo.run.logs import read_metrics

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



notebook("02_audit_latent_dynamics.ipynb", [
    ("md", """# 02 · Audit a checkpoint's latent dynamics

KIPPO learns, next to the policy, a linear latent model of the environment:

$$y_t = \\phi_x(x_t), \\qquad y_{t+1} \\approx K\\, y_t + B\\, \\phi_u(u_t), \\qquad \\hat x_t = \\phi_x^{-1}(y_t).$$

This notebook audits that model with `koopman_tools`, in the order a reviewer would ask:

1. **Spectrum** of $K$: does the latent model predict growth, decay or oscillation?
2. **Latent trajectories**: what the encoder does with real rollouts (3D PCA).
3. **Multi-step prediction**: error vs horizon of the learned model against DMDc / EDMDc baselines.
4. **Control**: is $(K, B)$ controllable, and does an LQR designed on it balance the real system?

`CHECKPOINT` is the one input. By default it is `zoo:InvertedPendulum-v4`, the KIPPO agent that
ships with kippo (1M steps, seed 1; `kippo zoo` lists the others), so the notebook runs in about a
minute. Give your own KIPPO / KIRPO run directory or checkpoint file instead (a PPO checkpoint has
no latent model to audit); a run directory that does not exist yet is first trained there (a short
KIPPO run on `InvertedPendulum-v4`, `TRAIN_STEPS` steps: 2-4 minutes on 2 CPU cores at 32k).
`kippo inspect CHECKPOINT --out DIR` writes the same analyses as an HTML report; this notebook shows
the steps one by one."""),
    ("code", """import os
CHECKPOINT = os.environ.get("KIPPO_NB_CHECKPOINT", "zoo:InvertedPendulum-v4")
TRAIN_STEPS = int(os.environ.get("KIPPO_NB_STEPS", "32768"))  # only used to train a missing run directory
EPISODES = int(os.environ.get("KIPPO_NB_EPISODES", "10"))      # rollouts for the analyses and for control
H_MAX = int(os.environ.get("KIPPO_NB_H_MAX", "20"))            # longest prediction horizon, in agent steps"""),
    ("code", """%matplotlib inline
import tempfile
import warnings
from IPython.display import Image, display
from kippo import checkpoint, zoo

import gymnasium  # noqa: F401  (first: importing it installs gymnasium's own warning filters)
warnings.filterwarnings("ignore", message=".*is out of date.*")  # the -v4 MuJoCo envs have a v5
warnings.filterwarnings("ignore", message="pkg_resources is deprecated")  # pykoopman's import
figures = tempfile.TemporaryDirectory(prefix="kippo_audit_")  # koopman_tools' plots write PNGs (for kippo inspect)
FIG_DIR = figures.name  # displayed inline below; removed when the kernel stops

if zoo.is_name(CHECKPOINT) or CHECKPOINT.endswith(".pt"):
    ckpt_file = checkpoint.resolve_path(CHECKPOINT)  # a clear error if there is no such agent or file
else:
    ckpt_file = checkpoint.checkpoint_path(CHECKPOINT)
if not os.path.exists(ckpt_file):
    from kippo.config import TrainConfig
    from kippo.training import train
    small = TRAIN_STEPS < 2048  # a tiny budget, for a quick try
    cfg = TrainConfig(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=TRAIN_STEPS,
                      run_dir=CHECKPOINT, progress=False,
                      **(dict(num_steps=64, num_minibatches=4, update_epochs=2, hidden_size=32, latent_dim=8,
                              track_tensorboard=False) if small else {}))
    results = train(cfg)
    print(f"trained {TRAIN_STEPS} steps: final EWMA {results[0].final_ewma}, CTE {results[0].cte}")
print("checkpoint:", ckpt_file)"""),
    ("md", """## Load

`koopman_tools.load` reads the checkpoint once: the policy, the latent model, $K$ and $B$ as
float64 arrays, and the observation statistics saved at training time, kept frozen (every
analysis below sees exactly the inputs the policy saw)."""),
    ("code", """import numpy as np
import pandas as pd
import koopman_tools as kt

model = kt.load(CHECKPOINT)
print(model.name)
print(f"dt = {model.dt} s, obs dim {model.obs_dim}, action dim {model.act_dim}, "
      f"latent dim {model.latent_dim}, latent action dim {model.latent_action_dim}, "
      f"trained on {model.config['horizon']}-step predictions")"""),
    ("md", """## 1 · Eigenvalues of K

$K$ is a discrete-time operator (one agent step of `dt` seconds), so each eigenvalue $\\lambda$ says
what one latent mode does per step: $|\\lambda| < 1$ decays, $|\\lambda| = 1$ persists,
$|\\lambda| > 1$ **grows**, and the angle of $\\lambda$ is its oscillation per step
(frequency $|\\arg\\lambda| / (2\\pi\\,dt)$ Hz).

* **Healthy:** every eigenvalue on or inside the unit circle, most well inside (fast-decaying
  modes), a few close to 1 (slow modes: positions, slowly varying quantities), complex pairs at
  plausible frequencies.
* **Suspicious:** eigenvalues outside the circle mean the latent model predicts exponential
  growth — open-loop predictions blow up with the horizon (a mode with $|\\lambda| = 1.1$ grows
  $1.1^{20} \\approx 6.7\\times$ in 20 steps). One eigenvalue just above 1 can be physics (the upright
  pendulum *is* unstable without control); several, or far outside, are a badly trained model.
  Many eigenvalues near 0 are latent dimensions the model does not use; eigenvalues on the
  negative real axis flip sign every step (an oscillation at the Nyquist frequency), rarely
  physical.

The line `SPECTRAL_RADIUS = ...` (the largest $|\\lambda|$, full precision) is for scripts that read
this notebook's output."""),
    ("code", """spec = kt.spectrum(model)
print(f"SPECTRAL_RADIUS = {spec.spectral_radius!r}")
print(f"{spec.n_outside_unit_circle} of {len(spec.eigenvalues)} eigenvalues outside the unit circle "
      f"({'stable' if spec.stable else 'UNSTABLE'} latent dynamics)")
display(Image(kt.plot_spectrum(spec, os.path.join(FIG_DIR, "spectrum.png"), f"eigenvalues of K ({model.env_id})")))
pd.DataFrame({"Re λ": spec.eigenvalues.real, "Im λ": spec.eigenvalues.imag, "|λ|": spec.magnitude,
              "f (Hz)": spec.frequency_hz, "damping ζ": spec.damping_ratio}).head(10)"""),
    ("md", """## 2 · Latent trajectories

`collect` rolls out the saved (deterministic) policy and encodes every observation,
$y_t = \\phi_x(x_t)$. The latent space has many dimensions; its first three principal axes usually
carry most of the variance (printed below). Look for smooth, repeatable curves: episodes from
similar starts should follow similar paths. A tangled cloud or jumps between consecutive steps
mean the encoder is not giving the linear model an easy state to propagate. The plot is
interactive when `plotly` is installed (`uv pip install plotly`), otherwise a matplotlib 3D view."""),
    ("code", """traj = kt.collect(model, episodes=EPISODES, seed=0, progress=False)
print(f"{traj.n_episodes} episodes, {len(traj)} transitions; policy return "
      f"{traj.episode_returns.mean():.1f} ± {traj.episode_returns.std():.1f}, lengths {traj.episode_lengths.tolist()}")
pca = kt.latent_pca(traj.latents, n=3)
print("explained variance ratio of the first principal axes:", np.round(pca.explained_variance_ratio, 3))
coords = np.zeros((len(traj), 3))
coords[:, :pca.coords.shape[1]] = pca.coords  # pad when the latent space has fewer than 3 dimensions"""),
    ("code", """from matplotlib.figure import Figure
try:
    import plotly.graph_objects as go
except ImportError:
    go = None

if go is not None:
    fig = go.Figure()
    for e in range(traj.n_episodes):
        r = traj.episode == e
        fig.add_trace(go.Scatter3d(x=coords[r, 0], y=coords[r, 1], z=coords[r, 2], mode="lines",
                                   name=f"episode {e}", line=dict(width=3)))
    starts = traj.step == 0
    fig.add_trace(go.Scatter3d(x=coords[starts, 0], y=coords[starts, 1], z=coords[starts, 2], mode="markers",
                               name="starts", marker=dict(size=4, color="black")))
    fig.update_layout(scene=dict(xaxis_title="PC1", yaxis_title="PC2", zaxis_title="PC3"), height=600,
                      title="latent trajectories (first three principal axes)")
    fig.show()
else:  # matplotlib's object API: koopman_tools' plots switch pyplot to the Agg backend
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for e in range(traj.n_episodes):
        r = traj.episode == e
        ax.plot(coords[r, 0], coords[r, 1], coords[r, 2], lw=1, alpha=0.8)
    starts = traj.step == 0
    ax.scatter(coords[starts, 0], coords[starts, 1], coords[starts, 2], color="k", s=12, label="episode starts")
    ax.set(xlabel="PC1", ylabel="PC2", zlabel="PC3", title="latent trajectories (first three principal axes)")
    ax.legend()
    display(fig)"""),
    ("md", """## 3 · Multi-step prediction vs DMDc / EDMDc

From real states $x_t$ of held-out episodes and the actions actually applied (clipped to the action
box), each model predicts $k = 1 \\dots H_{max}$ steps ahead open loop; $e(k)$ is the mean absolute
error of $\\hat x_{t+k}$ in normalised-observation space and CTE$(H)$ the thesis' cumulative error
(Eq. 4.2). The first 70% of the episodes fit the baselines, the rest score every model; windows
never cross an episode end. Every model is one predictor of `kt.PREDICTORS` (fit on training
episodes, predict $k$ steps from a start state and the applied actions): `kippo inspect` and
`kippo view` use the same ones.

* **persistence** ($\\hat x_k = x_0$) is the floor: a model that does not beat it has learned nothing.
* **DMDc (affine)** is the natural linear baseline: $x_{k+1} = A x_k + B u_k + c$, fitted by least
  squares on the same data. The constant $c$ matters: the observations are normalised (an affine
  map), so even a linear system has affine dynamics in them. Beating it is what the nonlinear
  encoder/decoder has to earn.
* **EDMDc (RBF, poly2)** lift the state with fixed nonlinear dictionaries (pykoopman's observables;
  importing pykoopman takes 20-35 s) and fit the same affine model with a ridge penalty chosen on a
  validation split of the training episodes.

Errors at or below the **float32 floor** (the error of a prediction one float32 spacing off) are
round-off: such models tie, they are not ranked.

An error that grows with the horizon is expected — errors compound — but how it grows matters:
linear-ish growth that flattens is a usable model; exponential growth (a straight line rising on
the log axis) means unstable modes (see the spectrum) amplify every error; a curve that beats the
baselines at $k = 1$ and loses to them later has learned the one-step map but not the dynamics.
The trainer fits the latent model on predictions up to its `horizon` (printed above): a kink in
the learned curve at $k$ = horizon marks the end of what it was trained for.

The data matter too: a policy that balances well barely moves the state, so persistence is hard to
beat and a linear fit of near-equilibrium data is almost exact (tiny baseline errors). Sampled
actions (`kt.collect(model, deterministic=False)`) excite more of the dynamics."""),
    ("code", """import time
t0 = time.perf_counter()
report, fitted = kt.evaluate_predictions(model, traj, h_max=H_MAX, seed=0,
                                         predictors=("learned", "persistence", "dmdc", "edmdc_rbf", "edmdc_poly2"))
print(f"fitted and scored {len(fitted)} predictors in {time.perf_counter() - t0:.1f} s (pykoopman's import included)")
for note in report.notes:
    print("note:", note)
print("ranking at H_max (ties at float32 resolution grouped):", report.ranking())
display(Image(kt.plot_errors(report, os.path.join(FIG_DIR, "errors.png"), model.name)))
pd.DataFrame(report.table()).T"""),
    ("md", """Each affine fit's conditioning: the numerical rank of the regressors $[z, u]$, their condition
number, and the ridge penalty chosen on validation episodes (relative to the regressors' scale)."""),
    ("code", """pd.DataFrame({n: {k: d.get(k) for k in ("lifted_dim", "rank", "n_regressors", "condition_number", "relative_ridge")}
              for n, d in report.fits.items() if "rank" in d}).T"""),
    ("md", """### Evidence for each mode

An eigenvalue of $K$ is a claim about the data: along the held-out trajectories, the eigenfunction
$\\psi_i(x) = w_i^H \\phi_x(x)$ ($w_i$ a left eigenvector) must satisfy
$\\psi_i(x_{t+1}) = \\lambda_i \\psi_i(x_t) + w_i^H B \\phi_u(u_t)$. `kt.latent_modes` measures, per mode,
its **excitation** (share of the latent motion it carries) and its **residual** $\\rho_i$ (how badly
that equation fails, relative to $|\\psi_i|$; the residual of ResDMD). Modes are ranked by excitation.
A mode is supported when it is excited and $\\rho_i \\le 0.1$; an unstable mode's *instability* is
supported only when $|\\lambda_i| - \\rho_i > 1$. The same analysis of the affine DMDc's $A$
(`kt.linear_modes`) lets the two spectra be compared mode by mode: an instability of $K$ is the
system's only when it is supported and DMDc has a matching unstable eigenvalue."""),
    ("code", """test = report.test_episodes
modes = kt.latent_modes(model, traj, test)
dmdc_modes = kt.linear_modes(fitted["dmdc"], traj, test, model.dt)
match = kt.match_modes(modes, dmdc_modes)
print(f"{modes.n_supported} of {len(modes)} modes of K supported; {modes.n_unstable} unstable, "
      f"{modes.n_unstable_supported} with a supported instability")
display(pd.DataFrame(modes.rows(top=10)).T)
pd.DataFrame({"μ (DMDc)": dmdc_modes.eigenvalues, "excitation": dmdc_modes.excitation, "residual": dmdc_modes.residual,
              "nearest λ (K)": modes.eigenvalues[match.nearest], "|λ − μ|": match.distance, "match": match.match})"""),
    ("md", """## 4 · Controllability and LQR on (K, B)

If $(K, B)$ is a faithful model, a controller designed on it should work on the real system.

**Controllability** asks whether the latent input $B v$ can steer every latent direction: rank of
$[B, KB, \\dots, K^{n-1}B]$ equal to $n$. A lower rank means some modes cannot be moved by any
input; the PBH test names them. If an uncontrollable mode decays on its own ($|\\lambda| < 1$) the
pair is still **stabilisable** and an LQR exists; an uncontrollable mode on or outside the circle
makes LQR impossible (`NotStabilisableError`). Note $B$ is $L \\times L_u$ with $L_u = L$ by default,
so $(K, B)$ is usually controllable in the latent space — the real bottleneck is that the latent
input $\\phi_u(u)$ only spans an `act_dim`-dimensional set.

`kt.lqr` solves the discrete-time LQR ($Q = I$, $R = I$) for $v = -G y$; the closed-loop
eigenvalues $K - BG$ must lie inside the unit circle."""),
    ("code", """ctrb = kt.controllability(model)
print(f"controllability rank {ctrb.rank} of {ctrb.n} ({'controllable' if ctrb.controllable else 'NOT controllable'}), "
      f"stabilisable: {ctrb.stabilisable}, uncontrollable modes: {len(ctrb.uncontrollable_modes)}")
try:
    design = kt.lqr(model)
    cl = np.abs(design.closed_loop_eigenvalues).max()
    print(f"LQR on (K, B): |G| = {np.linalg.norm(design.gain):.3g}, closed-loop spectral radius {cl:.4f} "
          f"(open loop {spec.spectral_radius:.4f})")
except kt.NotStabilisableError as e:
    design = None
    print("no LQR:", e)"""),
    ("md", """### Closed loop in the real environment

`run_controller` runs a latent LQR controller and the trained policy on the same episode seeds.
The controller encodes each observation, regulates $y$ toward $y^* = \\phi_x(x^*)$ ($x^*$ the zero
raw state: upright and centred) and turns the latent command into an action through
$\\phi_u(u) \\approx \\phi_u(0) + J u$, $J = \\partial\\phi_u / \\partial u$ at $u = 0$:

* `design="latent"`: the LQR on $(K, B)$ above, the action by least squares from $v$;
* `design="action"` (the default of `kippo inspect`): an LQR on $(K, BJ)$ directly over the action,
  optimal for the latent inputs $\\phi_u$ can actually produce.

A controller that balances as long as the policy (returns close to the policy's) says the latent
model is control-grade; one that fails within a few steps says it predicts well only along the
policy's own trajectories."""),
    ("code", """rows, reports = {}, {}
for how in ("latent", "action"):
    try:
        reports[how] = kt.run_controller(model, episodes=EPISODES, seed=0, design=how,
                                         policy_report=next(iter(reports.values()), None))
    except kt.NotStabilisableError as e:
        print(f"design={how}: not stabilisable: {e}")
        continue
    r = reports[how]
    rows[f"latent LQR (design={how})"] = {"return mean": r.controller_returns.mean(), "return std": r.controller_returns.std(),
                                           "length mean": r.controller_lengths.mean()}
if reports:
    r = next(iter(reports.values()))
    rows["trained policy"] = {"return mean": r.policy_returns.mean(), "return std": r.policy_returns.std(),
                              "length mean": r.policy_lengths.mean()}
pd.DataFrame(rows).T"""),
    ("code", """if reports:
    fig = Figure(figsize=(8, 3.5))
    ax = fig.subplots()
    first = next(iter(reports.values()))
    curves = [(f"LQR design={k}", r.controller_obs_norms) for k, r in reports.items()]
    for j, (label, norms) in enumerate(curves + [("trained policy", first.policy_obs_norms)]):
        for i, n in enumerate(norms[:3]):
            ax.semilogy(n, color=f"C{j}", alpha=0.8, label=label if i == 0 else None)
    ax.set(xlabel="step", ylabel="|x_raw − x*|", title="distance to the target state (first episodes)")
    ax.grid(alpha=0.3); ax.legend(fontsize=8)
    display(fig)"""),
    ("md", """## Next

* `kippo inspect CHECKPOINT --out DIR` runs all of this (plus an LQR on the affine DMDc fit as a
  reference controller) and writes `report.html`, `summary.json` and `trajectories.npz`; add
  `--baselines all` for the EDMDc fits.
* Compare checkpoints of one run over training, or KIPPO settings (latent dimension, horizon,
  loss weights) with `kippo grid` / `kippo sweep` — notebook 03 analyses a sweep."""),
])


notebook("03_sweep_analysis.ipynb", [
    ("md", """# 03 · Analyse a hyperparameter sweep

`kippo sweep` trains KIPPO configurations sampled from a search space (thesis Table 4.8: latent
dimension, horizon, layers, neurons and the three loss weights) on several environments, plus the
PPO baseline, and writes one row per (trial, environment) to `SWEEP_DIR/results.csv`.
`kippo analyze SWEEP_DIR` turns that into the thesis' Section 4.3: each trial standardised against
the baseline, random-forest importance of each hyperparameter, box plots and contour plots. This
notebook runs the same analysis step by step with the `kippo.experiments.analysis` functions.

`SWEEP_DIR` is the one input: the `--out` of a `kippo sweep`.

**If `SWEEP_DIR` holds no results.csv, the notebook writes a *synthetic* sweep there** — results.csv and
sweep.json in the sweep's format, with numbers made up from a formula shown below, not trained.
A real sweep trains every trial on every environment with several seeds (the thesis: 300 trials ×
6 environments × 4 seeds, days of CPU time; even a toy sweep takes minutes), far too slow for a
notebook default. The synthetic results have a known, planted structure, so you can check that the
analysis recovers it. To analyse real results, point `SWEEP_DIR` at a sweep directory
(environment variable `KIPPO_NB_SWEEP_DIR`), e.g. after

```
kippo sweep --envs InvertedPendulum-v4 --num-samples 20 --seeds 1 2 --steps 50000 --out runs/my_sweep
```"""),
    ("code", """import os
SWEEP_DIR = os.environ.get("KIPPO_NB_SWEEP_DIR", "runs/notebook_sweep_synthetic")
N_TRIALS = int(os.environ.get("KIPPO_NB_TRIALS", "120"))  # only used to synthesise a missing SWEEP_DIR
N_TREES = int(os.environ.get("KIPPO_NB_TREES", "500"))    # random-forest size (kippo analyze --n-estimators)
CLAIM_REPS = int(os.environ.get("KIPPO_NB_CLAIM_REPS", "2000"))  # bootstrap resamples per claim (--claim-reps)"""),
    ("md", """## The sweep format (and the synthetic default)

`results.csv` has one row per (trial, env): `trial_id`, `kind` (`trial` or `baseline`), `algo`,
`env`, `status` (`ok` / `error`), one column per hyperparameter, then the final EWMA return's mean
and std over the seeds (`final_ewma_mean`, `final_ewma_std`), the CTE, wall time, seeds, steps,
`finished_at` and `error`. `sweep.json` records the search space and the hyperparameter names.

The cell below writes that format only when `SWEEP_DIR` holds no results.csv, with the sweep's own
writer (`ResultsFile`), sampler and trial ids. The planted truth: the standardised mean return rises
with the state-prediction weight ω3, falls with the horizon, and peaks when ω1 ≈ ω2 (an
interaction); the layers and neurons do nothing; a few trials "diverged" (status `error`).
Its `sweep.json` names the method `kippo (synthetic)`, so `kippo sweep` refuses to continue it as a
real sweep."""),
    ("code", """import json
import numpy as np
from kippo.experiments.space import load_space, sample, trial_id
from kippo.experiments.sweep import ResultsFile, result_columns, results_path

# made-up PPO baselines: (mean, std over seeds) of the final EWMA return
SYNTHETIC_BASELINES = {"InvertedPendulum-v4": (850.0, 120.0), "Hopper-v4": (1600.0, 350.0)}


def planted(p: dict) -> tuple[float, float]:
    \"\"\"The synthetic truth (a real sweep has no formula): standardised mean and std of a trial.\"\"\"
    z_mean = 1.5 * p["w_pred_state"] - 0.1 * p["horizon"] - 2.0 * (p["w_rec"] - p["w_pred_latent"]) ** 2 + 0.3
    z_std = np.exp(0.6 * p["horizon"] / 10 - 0.4 * p["w_pred_state"])
    return z_mean, z_std


def synthesise_sweep(sweep_dir: str, n_trials: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    space = load_space(None)  # thesis Table 4.8
    params = list(space)
    os.makedirs(sweep_dir, exist_ok=True)
    with open(os.path.join(sweep_dir, "sweep.json"), "w") as f:
        json.dump({"synthetic": True, "algo": "kippo (synthetic)", "baseline_algo": "ppo", "space": space,
                   "param_names": params, "envs": list(SYNTHETIC_BASELINES), "seeds": [1, 2, 3, 4],
                   "steps": None, "seed": seed, "overrides": {}, "sweep_dir": os.path.abspath(sweep_dir)}, f, indent=2)
    out = ResultsFile(results_path(sweep_dir), result_columns(params))
    common = {"seeds": "1 2 3 4", "steps": 1_000_000, "finished_at": "synthetic"}
    for env, (mu, sigma) in SYNTHETIC_BASELINES.items():
        out.append({"trial_id": trial_id("ppo", {}), "kind": "baseline", "algo": "ppo", "env": env, "status": "ok",
                    "final_ewma_mean": mu, "final_ewma_std": sigma, **common})
    for i, p in enumerate(sample(space, n_trials, seed)):
        z_mean, z_std = planted(p)
        for env, (mu, sigma) in SYNTHETIC_BASELINES.items():
            row = {"trial_id": trial_id("kippo", p), "kind": "trial", "algo": "kippo", "env": env, **p, **common}
            if i % 25 == 7:  # a few failed trials: the analysis leaves them out
                row.update(status="error", error="DivergenceError: a loss became NaN (synthetic)")
            else:
                row.update(status="ok", final_ewma_mean=mu + sigma * (z_mean + rng.normal(0, 0.25)),
                           final_ewma_std=sigma * z_std * np.exp(rng.normal(0, 0.15)),
                           cte_mean=0.05 + 0.02 * p["horizon"] * rng.uniform(0.5, 1.5), cte_std=0.01,
                           wall_s=rng.uniform(3000, 6000))
            out.append(row)


if not os.path.exists(results_path(SWEEP_DIR)):
    synthesise_sweep(SWEEP_DIR, N_TRIALS)
    print(f"wrote a SYNTHETIC sweep ({N_TRIALS} trials, {len(SYNTHETIC_BASELINES)} envs) to {SWEEP_DIR}")
print("sweep:", os.path.abspath(SWEEP_DIR))"""),
    ("md", """## Load

`load_sweep` reads the last row per (trial, env) of results.csv (a continued sweep may have
appended a row twice) and the hyperparameter names from sweep.json."""),
    ("code", """import pandas as pd
from kippo.experiments.analysis import AnalyzeConfig, analyze, baseline_table, load_sweep, standardise
from kippo.experiments.plots import ordered

df, params = load_sweep(SWEEP_DIR)
params = ordered(params)  # the thesis' order (Table 4.8), as kippo analyze lists them
trials = df[df["kind"] != "baseline"]
print(f"{trials['trial_id'].nunique()} trials (+ baseline) x {df['env'].nunique()} envs; "
      f"hyperparameters: {', '.join(params)}")
print(df.groupby(["kind", "status"]).size().to_string())
df.head()"""),
    ("md", """## Standardise against the baseline

Environments have different return scales, so each trial is measured in units of the baseline's
spread on that environment, from the baseline's mean $\\mu_b$ and std $\\sigma_b$ over seeds:

$$z_{mean} = \\frac{\\text{mean} - \\mu_b}{\\sigma_b} \\quad (0 = \\text{baseline}, > 0 \\text{ better}), \\qquad
z_{std} = \\frac{\\text{std}}{\\sigma_b} \\quad (1 = \\text{baseline}, < 1 \\text{ less variable}),$$

then averaged over the environments. Only trials with an `ok` row on every environment enter.
The baseline comes from the sweep's own baseline trial, or from `--baseline CSV` (`baseline=` in
`AnalyzeConfig`, e.g. the `compare.csv` of `kippo compare`)."""),
    ("code", """from kippo.experiments.space import THESIS_SPACE

# contour plots: the thesis' 13 pairs when the sweep searched Table 4.8's space, else every pair
PAIRS = "thesis" if set(THESIS_SPACE) <= set(params) else "all"
cfg = AnalyzeConfig(SWEEP_DIR, pairs=PAIRS, n_estimators=N_TREES, claim_reps=CLAIM_REPS, progress=False)
base, notes = baseline_table(df, cfg)
for n in notes:
    print(n)
print(pd.DataFrame(base, index=["mu_b", "sigma_b"]).T.to_string())
std_df = standardise(df, params, base)
print(f"{len(std_df)} trials standardised; best by z_mean:")
std_df.sort_values("z_mean", ascending=False).head(5)"""),
    ("md", """## Importance, box and contour plots: `analyze`

`analyze(cfg)` is `kippo analyze SWEEP_DIR`: it repeats the two steps above, fits the random
forests (`importance`), draws every figure with `kippo.experiments.plots` and writes the PNGs,
`standardized.csv`, `importance.csv` and `analysis.md` into `SWEEP_DIR/analysis`.

**Hyperparameter importance.** A random forest predicts $z_{mean}$ (and, separately, $z_{std}$) from
the hyperparameters; the impurity importance of each (summing to 1) says how much of the forest's
explained variation it carries. Read it as *where to look*, not as an effect size: it has no sign
(the box plots give the direction), it shares credit between interacting parameters, and with few
trials it is noisy — parameters with many distinct values (the loss weights, 21 levels) can pick
up importance from noise that 3-level ones (layers) cannot."""),
    ("code", """from IPython.display import Image, display

result = analyze(cfg)
print(f"wrote {len(result['pngs'])} figures and {os.path.basename(result['md'])} to {result['out']}")
imp = result["importance"]
display(Image(result["pngs"]["importance"]))
imp.sort_values("z_mean", ascending=False)"""),
    ("md", """## Box plots: one hyperparameter at a time

Trials grouped by one hyperparameter's value (the loss weights in four ranges). Left: standardised
mean, each box coloured by its median — blue better than the baseline, white equal, red worse.
Right: standardised std — green less variable than the baseline, purple more. The dashed line is
the baseline (0 and 1). A trend across boxes, larger than the boxes' spread, is an effect; boxes
that all look alike mean the parameter does not matter over this range."""),
    ("code", """for key, path in result["pngs"].items():
    if key.startswith("box_"):
        display(Image(path))"""),
    ("md", """## Contour plots: pairs of hyperparameters

The standardised mean and std over two hyperparameters at once (trials averaged per distinct pair,
then interpolated; the dots are the trials). They show interactions a box plot averages away —
e.g. a diagonal ridge means the two parameters must move together. Interpolation between sparse
points is a guess: trust regions with many dots. Shown here: the pairs among the four most
important hyperparameters (all the others are PNGs in the analysis folder)."""),
    ("code", """top = list(imp.sort_values("z_mean", ascending=False).index[:4])
shown = [k for k in result["pngs"] if k.startswith("contour_")
         and all(p in top for p in k[len("contour_"):].split("__"))]
for key in shown:
    display(Image(result["pngs"][key]))
print(f"{len(shown)} of {sum(k.startswith('contour_') for k in result['pngs'])} contour plots shown; "
      f"the rest are in {result['out']}")"""),
    ("md", """## The thesis' claims, one by one

`analyze` also checks the thesis' Section 4.3 claims (`kippo.experiments.claims.CLAIMS`: "ω2 below
0.5 beats the baseline", "latent 16 degrades", "depth does not matter", ...). Each is one statistic
of the trials with a 95 % bootstrap interval over them: **supports** when the interval lies on the
claim's side of its threshold, **contradicts** when it lies on the other, **cannot tell** when it
straddles it. A box plot of a few dozen trials always shows some trend; the interval says whether
it is more than the noise. `claims.csv` in the analysis folder holds the same table."""),
    ("code", """claims = result["claims_df"]
view = claims[claims["env"] == "all"]
print(view["verdict"].value_counts().to_string())
view[["figure", "thesis", "statistic", "claimed", "value", "ci_low", "ci_high", "verdict"]]"""),
    ("md", """## Reading the synthetic default

With the synthetic sweep, the analysis should find what was planted: for the mean, ω3
(`w_pred_state`) first, then ω2, the horizon and ω1 (ω1 and ω2 matter only through their
difference), and the latent dimension, layers and neurons at the bottom; for the std, the horizon
and ω3 (the only inputs of the planted std). The box plots rise with ω3 and fall with the horizon;
the ω1 × ω2 contour is blue along its diagonal and red in the off-diagonal corners. The noise added
per environment blurs all of it — with 120 trials, as with a real sweep of that size. With a real
sweep nothing is planted: the same reading applies, without the answer key."""),
])

notebook("04_compare_and_ablate.ipynb", [
    ("md", """# 04 · Baseline comparison and loss ablation (thesis Section 4.2)

Does the Koopman-inspired representation help, and which of its losses does the work? This
notebook runs the thesis' two experiments from Python, with the functions behind `kippo compare`
(Table 4.3, Figure 4.2) and `kippo ablate` (Table 4.7):

- **compare**: PPO and KIPPO over the *same* seeds; mean and std over seeds of the final EWMA of
  the episodic return, and the % difference to PPO;
- **ablate**: KIPPO with its loss subsets — reconstruction only; + latent prediction; + state
  prediction (all three) — with the final EWMA and the CTE of the latent model.

Everything goes into `OUT`; re-running continues (finished runs are skipped, interrupted ones
resume). The default budget (2 seeds x 20,480 steps on InvertedPendulum-v4) takes a few minutes on
2 CPU cores and says little; the thesis uses 4 seeds x 1M steps. To read a finished reproduction
instead of training, point the notebook at its folders (made by the commands in
`docs/results/README.md`): `KIPPO_NB_COMPARE_OUT=runs/repro KIPPO_NB_STEPS=1000000
KIPPO_NB_SEEDS="1 2 3 4" KIPPO_NB_ABLATE_OUT=runs/ablate_ip KIPPO_NB_ABLATE_STEPS=204800`."""),
    ("code", """import os
ENV = os.environ.get("KIPPO_NB_ENV", "InvertedPendulum-v4")
SEEDS = tuple(int(s) for s in os.environ.get("KIPPO_NB_SEEDS", "1 2").split())
STEPS = int(os.environ.get("KIPPO_NB_STEPS", "20480"))  # per run: 10 iterations of 2048 steps
COMPARE_OUT = os.environ.get("KIPPO_NB_COMPARE_OUT", "runs/notebook_compare")
ABLATE_OUT = os.environ.get("KIPPO_NB_ABLATE_OUT", "runs/notebook_ablate")
ABLATE_STEPS = int(os.environ.get("KIPPO_NB_ABLATE_STEPS", STEPS))

# the test suite runs this notebook on a tiny budget: shorter rollouts, smaller networks
TINY = dict(num_steps=64, num_minibatches=4, update_epochs=2, hidden_size=32) if STEPS < 2048 else {}
print(f"{ENV}, seeds {list(SEEDS)}, {STEPS} steps per run (ablation: {ABLATE_STEPS})"
      f"{' (tiny settings)' if TINY else ''}")"""),
    ("md", """## Compare PPO and KIPPO

`compare` trains each method's seeds batched in one process (`kippo train --seeds`), then writes
`compare.csv` / `compare.md` (Table 4.3), `compare_runs.csv` (one row per seed) and `curves.png`
(Figure 4.2: mean EWMA over seeds, the std shaded)."""),
    ("code", """import pandas as pd
from kippo.experiments.compare import CompareConfig, compare

cmp = compare(CompareConfig(env=(ENV,), seeds=SEEDS, steps=STEPS, algos=("ppo", "kippo"), out=COMPARE_OUT,
                            progress=False, overrides=dict(TINY)))
cols = ["method", "setting", "final_ewma_mean", "final_ewma_std", "pct_diff_mean", "pct_diff_std", "cte_mean", "wall_s"]
table = pd.DataFrame(cmp["rows"])[cols]
print(f"wrote {cmp['md']}, {cmp['csv']}, {cmp['png']}")
table"""),
    ("code", """from IPython.display import Image, display
display(Image(cmp["png"]))"""),
    ("md", """## Per seed: how sure is the difference?

Four seeds is what the thesis (and CleanRL's benchmarks) use, and four seeds carry little
evidence: a mean difference can come from one lucky seed. The dots below are the seeds. The
numbers are rliable's (Agarwal et al. 2021), as `kippo.experiments.stats` computes them and as
`docs/results/` reports them: the interquartile mean (IQM) of each method and the probability of
improvement P(KIPPO > PPO) (the chance that a random KIPPO seed ends above a random PPO seed; 0.5
is no difference), each with a stratified-bootstrap 95 % interval. An interval that holds 0.5
says these seeds cannot tell the methods apart."""),
    ("code", """import matplotlib.pyplot as plt
import numpy as np
from kippo.experiments.stats import compare_methods

per_seed = {r.label.split()[-1].upper(): np.array([run.final_ewma for run in r.runs]) for r in cmp["results"]}
fig, ax = plt.subplots(figsize=(4.5, 3.2))
for i, (name, v) in enumerate(per_seed.items()):
    ax.scatter(np.full(len(v), i), v, s=40, zorder=3)
    ax.hlines(v.mean(), i - 0.25, i + 0.25, color="k")
ax.set_xticks(range(len(per_seed)), list(per_seed))
ax.set_xlim(-0.6, len(per_seed) - 0.4)
ax.set_ylabel("final EWMA return")
ax.set_title(f"{ENV}: one dot per seed, line = mean")
ax.grid(alpha=0.3)
plt.show()

st = compare_methods(per_seed["KIPPO"], per_seed["PPO"], seed=0)
ci = lambda k: f"[{st[k + '_ci'][0]:.2f}, {st[k + '_ci'][1]:.2f}]"
print(f"IQM: KIPPO {st['iqm_a']:.2f} {ci('iqm_a')}, PPO {st['iqm_b']:.2f} {ci('iqm_b')}")
print(f"P(KIPPO > PPO) = {st['p_a_gt_b']:.3f} {ci('p_a_gt_b')} over {st['n_runs_a']} + {st['n_runs_b']} seeds")"""),
    ("md", """The performance profile (rliable's Fig. 5) shows the whole distribution of the seeds' final
returns: the fraction of seeds above each threshold τ, with a stratified-bootstrap 95 % band. One
curve above the other at every τ, with bands apart, is a win that no single summary can hide;
`docs/results/profiles.png` draws the same figure for the six environments at 1M steps."""),
    ("code", """from kippo.experiments.plots import performance_profiles

profile_png = os.path.join(COMPARE_OUT, "profiles.png")
performance_profiles([(ENV, per_seed)], profile_png)
display(Image(profile_png))"""),
    ("md", """## Ablate the representation's losses

`ablate` trains the baseline, the three loss subsets of Table 4.7, and two controls that keep
KIPPO's networks but drop its losses: "architecture alone" (the encoder trained by PPO's gradient)
and "random features" (the encoder frozen at its initialisation); `controls=False` leaves them out.
A loss is switched off by giving it weight 0; the others keep their weights (0.75 / 0.1 / 0.5).
The CTE is the latent model's multi-step prediction error on the last rollout (thesis Eq. 4.2):
with the reconstruction loss alone nothing trains K and B to predict, so its CTE should be the
worst of the three subsets (the controls' K and B never train at all)."""),
    ("code", """from kippo.experiments.ablate import AblateConfig, ablate

abl = ablate(AblateConfig(env=(ENV,), seeds=SEEDS, steps=ABLATE_STEPS, out=ABLATE_OUT, progress=False,
                          overrides=dict(TINY)))
ab = pd.DataFrame(abl["rows"])[["method", "setting", "final_ewma_mean", "final_ewma_std", "cte_mean", "cte_std"]]
print(f"wrote {abl['md']}, {abl['csv']}")
ab"""),
    ("code", """fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
labels = [s.replace(" + ", "\\n+ ") for s in ab["setting"]]
a1.bar(range(len(ab)), ab["final_ewma_mean"], yerr=ab["final_ewma_std"], capsize=4, color="tab:blue")
a1.set_xticks(range(len(ab)), labels, fontsize=8)
a1.set_ylabel("final EWMA return (mean ± std over seeds)")
koop = ab[ab["setting"] != "baseline"]
a2.bar(range(len(koop)), koop["cte_mean"].astype(float), yerr=koop["cte_std"].astype(float), capsize=4,
       color="tab:orange")
a2.set_xticks(range(len(koop)), [s.replace(" + ", "\\n+ ") for s in koop["setting"]], fontsize=8)
a2.set_yscale("log")
a2.set_ylabel("CTE (lower: better prediction)")
fig.suptitle(f"{ENV}: loss ablation (thesis Table 4.7)")
fig.tight_layout()
plt.show()"""),
    ("md", """## Reading it

The thesis found (Table 4.3) that KIPPO ends higher than PPO on most environments and with a
smaller spread over seeds, and (Table 4.7) that the state-space prediction loss is what lowers the
CTE. With this notebook's default budget, returns are still near their starting values and the
comparison is noise; the mechanics are the same at 1M steps. `docs/results/` holds this
repository's own 4 x 1M reproductions next to the thesis' numbers."""),
])

notebook("05_control_with_the_learned_model.ipynb", [
    ("md", """# 05 · What the learned model is good for as a controller

KIPPO's latent model $y' = K y + B\\, \\phi_u(u)$ is linear in the latent. This notebook asks what
that buys a control engineer, with `koopman_tools`:

1. **The policy's own closed loop in the latent space**: KIPPO's actor acts on $y$, so the model
   gives $y' = K y + B\\, \\phi_u(\\pi(y))$. Its Jacobian per step, against a DMD fit of the
   policy's latent trajectory: does the model describe the loop the agent is in, and does it contract?
2. **Koopman MPC** (Korda & Mezić 2018): a QP over a horizon $N$ on the learned model, the action box
   as exact constraints (OSQP), a cost on the observation read out of the latent, against the same
   MPC on DMDc fitted on the same rollouts, and the policy, on the same seeded episodes.

`CHECKPOINT` is the one input (default: the shipped LunarLander KIPPO agent, where the question is
open: its learned model predicts, but does it land?). `docs/results/control.md` holds the full
tables for the shipped agents; `kippo inspect CHECKPOINT --controllers mpc` writes them for yours."""),
    ("code", """import os
CHECKPOINT = os.environ.get("KIPPO_NB_CHECKPOINT", "zoo:LunarLanderContinuous-v3")
EPISODES = int(os.environ.get("KIPPO_NB_EPISODES", "6"))        # policy rollouts the baselines are fitted on
CONTROL_EPISODES = int(os.environ.get("KIPPO_NB_CONTROL_EPISODES", "5"))  # episodes per controller
HORIZONS = [int(n) for n in os.environ.get("KIPPO_NB_HORIZONS", "10 20").split()]
MAX_STEPS = int(os.environ.get("KIPPO_NB_MAX_STEPS", "300"))    # caps an episode (a quick look; 0: none)"""),
    ("code", """%matplotlib inline
import tempfile
import warnings

import gymnasium  # noqa: F401  (first: importing it installs gymnasium's own warning filters)
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Image, display

import koopman_tools as kt
from koopman_tools.closed_loop import plot_closed_loop, policy_closed_loop, verdict_text
from koopman_tools.mpc import closed_loop_control, task_cost
from koopman_tools.predictors import fit_predictors
from koopman_tools.trajectories import collect

warnings.filterwarnings("ignore", message=".*is out of date.*")
torch.set_num_threads(1)
model = kt.load(CHECKPOINT)
traj = collect(model, EPISODES, 12345, True, progress=False)
train = list(range(max(1, int(0.7 * EPISODES))))
test = [e for e in range(EPISODES) if e not in train]
print(model.name, f"{len(traj)} transitions; policy return {traj.episode_returns.mean():.1f}")"""),
    ("md", """## 1 · The policy's closed loop in the latent space

Left: the spectral radius of the Jacobian of $y \\mapsto K y + B \\phi_u(\\mathrm{clip}(\\pi(y)))$ at each
step (below 1: the model says the loop contracts there), with the DMD of the policy's latents and
$K$ alone marked. Where the policy's action is clipped the loop is locally open (the clip's
derivative is 0), so the Jacobian is $K$'s own dynamics there."""),
    ("code", """cl = policy_closed_loop(model, traj)
print(verdict_text(cl))
figures = tempfile.TemporaryDirectory(prefix="kippo_control_")
display(Image(plot_closed_loop(cl, os.path.join(figures.name, "closed_loop.png"), model.name)))"""),
    ("md", """## 2 · Koopman MPC on the learned model and on DMDc

The task's target and weights come from `koopman_tools.mpc.TARGETS` (LunarLander: on the pad at
rest). Every controller runs the same seeded episodes as the policy. The learned model's action
encoder is re-linearised at each step's previous action; the latent is read out to the observation
by least squares (its held-out error is printed)."""),
    ("code", """cost = task_cost(model)
print("target:", cost.note)
fitted = fit_predictors(["learned", "dmdc"], model, traj, train)
res = closed_loop_control(model, traj, fitted, train, test, CONTROL_EPISODES, 12345, HORIZONS, cost=cost,
                          max_steps=MAX_STEPS or None)
print("latent read-out held-out RMSE:", {k: round(v["rmse"], 4) for k, v in res["readouts"].items()})
for r in res["controllers"]:
    if "error" in r:
        print(f"{r['label']:32s} {r['error']}")
        continue
    solve = f"solve {r['solve_ms_median']:.2f} ms, box {r['constraint_active_fraction']:.2f}, failed {r['failed_solves']}" \\
        if "solve_ms_median" in r else ""
    print(f"{r['label']:32s} return {r['return_mean']:8.1f} [{r['return_ci'][0]:.1f}, {r['return_ci'][1]:.1f}]"
          f"  length {r['length_mean']:6.0f}  {solve}")"""),
    ("code", """rows = [r for r in res["controllers"] if "error" not in r]
fig, ax = plt.subplots(figsize=(9, 3.5))
ax.barh([r["label"] for r in rows], [r["return_mean"] for r in rows],
        xerr=np.array([[r["return_mean"] - r["return_ci"][0], r["return_ci"][1] - r["return_mean"]] for r in rows]).T,
        color=["grey" if r["predictor"] == "policy" else "tab:blue" if r["predictor"] == "learned" else "tab:orange"
               for r in rows])
ax.set(xlabel="episode return (mean, 95 % bootstrap interval)", title=f"{model.env_id}: controllers on the same seeds")
ax.invert_yaxis()
fig.tight_layout()
plt.show()"""),
    ("md", """## Reading it

An MPC is only as good as its model at the MPC's horizon and its read-out: the learned model's
multi-step error (`kippo inspect`'s CTE table) and the read-out RMSE above are the first places to
look when the latent MPC fails where DMDc's does not. `docs/results/control.md` gives the answer on
the shipped agents, with 20 episodes per controller and the PPO agent's fits beside KIPPO's."""),
])

def build(name: str) -> nbformat.NotebookNode:
    cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in NOTEBOOKS[name]]
    for i, cell in enumerate(cells):  # stable ids: regenerating an unchanged notebook changes nothing
        cell.id = hashlib.sha1(f"{name}:{i}:{cell.source}".encode()).hexdigest()[:8]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


if __name__ == "__main__":
    names = sys.argv[1:] or list(NOTEBOOKS)
    for name in names:
        nbformat.write(build(name), os.path.join(HERE, name))
        print("wrote", os.path.join(HERE, name))
