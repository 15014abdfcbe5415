"""The policy's own closed loop in the latent space. KIPPO's actor-critic acts on the latent
y = phi_x(x_n) (the encoder is its input network), so along its episodes the learned model gives
the closed loop

    y' = F(y) = K y + B phi_u(clip(pi(y)))

whose Jacobian at step t is J_t = K + B dphi_u/du(u_t) dclip dpi/dy(y_t) ([L, L]; dclip is 1
inside the action box, 0 where the action is clipped). Its spectral radius
per step says whether the model believes the loop contracts there. Beside it, a DMD fit of the
policy's own latent trajectory y_t -> y_{t+1} (affine least squares over the episodes' steps,
what the data say the loop does): if the two agree, the learned model describes the loop the
agent is actually in."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from koopman_tools.loading import LoadedModel
from koopman_tools.regression import fit_affine
from koopman_tools.trajectories import Trajectories


def batch_jacobian(f, X: torch.Tensor) -> torch.Tensor:
    """Per row t the Jacobian of f at X[t], for an f that maps rows independently ([T, n] -> [T, k]):
    one backward pass per output dimension of sum_t f(X)[t, i] -> [T, k, n]."""
    X = X.detach().requires_grad_(True)
    with torch.enable_grad():
        Y = f(X)
        rows = [torch.autograd.grad(Y[:, i].sum(), X, retain_graph=i < Y.shape[1] - 1)[0] for i in range(Y.shape[1])]
    return torch.stack(rows, dim=1)


def jacobians(model: LoadedModel, x_n: np.ndarray) -> np.ndarray:
    """J_t [T, L, L] at the normalised observations x_n [T, d] (the policy's deterministic action)."""
    model.require_latent_model("the policy's closed-loop spectrum")
    km, ac, dev = model.koopman, model.actor_critic, model.device
    K = torch.as_tensor(model.K, dtype=torch.float64, device=dev)
    B = torch.as_tensor(model.B, dtype=torch.float64, device=dev)
    low = torch.as_tensor(model.action_low, dtype=torch.float32, device=dev)
    high = torch.as_tensor(model.action_high, dtype=torch.float32, device=dev)
    on_rows = lambda net: (lambda X: net(X.unsqueeze(0))[0])  # noqa: E731 - [T, n] -> [T, k] through a [1, T, n] net
    pi, phi_u = on_rows(ac.actor_mean), on_rows(km.action_encoder)

    x = torch.as_tensor(np.asarray(x_n, np.float32), device=dev)
    with torch.no_grad():
        y = on_rows(km.encoder)(x)  # [T, L]: the actor's input
        u_raw = pi(y)
        inside = ((u_raw > low) & (u_raw < high)).to(torch.float64)  # d clip / du per component
        u = torch.maximum(torch.minimum(u_raw, high), low)
    J_pi = batch_jacobian(pi, y).double()  # [T, A, L]
    J_u = batch_jacobian(phi_u, u).double()  # [T, La, A]
    return (K + B @ (J_u @ (inside.unsqueeze(-1) * J_pi))).detach().cpu().numpy()


def policy_closed_loop(model: LoadedModel, traj: Trajectories, episodes: Sequence[int] = ()) -> dict:
    """Per step of `episodes` (default all): the spectral radius of J_t; the DMD of the latent
    trajectory y_t -> y_{t+1} (affine, least squares over every step pair of those episodes) and
    its spectral radius; the eigenvalues of the mean Jacobian beside the DMD's; and the fraction
    of steps where J_t contracts (radius < 1)."""
    eps = list(episodes) or list(range(traj.n_episodes))
    rows = traj.rows(eps)
    x = np.asarray(traj.obs[rows], np.float64)
    J = jacobians(model, x)
    radius = np.abs(np.linalg.eigvals(J)).max(axis=1)  # [T]
    y = model.encode(x).astype(np.float64)
    y_next = model.encode(np.asarray(traj.next_obs[rows], np.float64)).astype(np.float64)
    fit = fit_affine(y, np.zeros((len(y), 0)), y_next)  # y' = A y + c: the loop the data show
    dmd_eigs = np.linalg.eigvals(fit.A)
    mean_eigs = np.linalg.eigvals(J.mean(axis=0))
    returns = traj.episode_returns[eps]
    # where the policy's action is clipped, d clip/du = 0 there: the loop is locally open (J_t = K) in those components
    clipped = np.any(traj.actions[rows] != traj.policy_actions[rows], axis=-1)
    saturated = float(np.mean(clipped))
    free = radius[~clipped]
    per_episode = [float(np.median(radius[traj.episode[rows] == e])) for e in eps]
    dmd_r = float(np.abs(dmd_eigs).max())
    med = float(np.median(radius))
    return {"episodes": eps, "steps": int(len(radius)), "radius": radius,
            "radius_median": med, "radius_p5": float(np.percentile(radius, 5)),
            "radius_p95": float(np.percentile(radius, 95)),
            "contracting_fraction": float(np.mean(radius < 1.0)), "saturated_fraction": saturated,
            "radius_median_unclipped": float(np.median(free)) if len(free) else float("nan"),
            "contracting_fraction_unclipped": float(np.mean(free < 1.0)) if len(free) else float("nan"),
            "radius_median_per_episode": per_episode, "episode_returns": returns,
            "mean_jacobian_eigenvalues": mean_eigs.astype(complex),
            "mean_jacobian_spectral_radius": float(np.abs(mean_eigs).max()),
            "dmd_eigenvalues": dmd_eigs.astype(complex), "dmd_spectral_radius": dmd_r,
            "dmd_rank": int(np.linalg.matrix_rank(fit.A)),
            "agree": bool(abs(med - dmd_r) <= 0.05 * max(med, dmd_r, 1e-12)),
            "open_loop_spectral_radius": float(np.abs(np.linalg.eigvals(model.K)).max())}


def verdict_text(cl: dict) -> str:
    """One sentence: does the model's loop contract along the policy's episodes, and does the
    data's DMD agree."""
    c = cl["contracting_fraction"]
    s = (f"Along the policy's episodes the learned closed loop y' = K y + B φu(π(y)) has spectral radius "
         f"{cl['radius_median']:.3f} (median; 5-95 %: {cl['radius_p5']:.3f}-{cl['radius_p95']:.3f}) and contracts "
         f"at {100 * c:.0f} % of the steps; the DMD of the policy's own latent trajectory has radius "
         f"{cl['dmd_spectral_radius']:.3f}")
    s += (", so the two agree (within 5 %)." if cl["agree"] else
          ", so they disagree: the model's loop is not the one the data show.")
    if cl.get("saturated_fraction", 0) > 0.05:
        s += (f" The policy's action is clipped at {100 * cl['saturated_fraction']:.0f} % of the steps; there the "
              "loop is locally open in the clipped components (the clip's derivative is 0), so J_t is K's own "
              "dynamics in those directions; at the unclipped steps the radius is "
              f"{cl['radius_median_unclipped']:.3f} (median), contracting at "
              f"{100 * cl['contracting_fraction_unclipped']:.0f} % of them.")
    return s


def plot_closed_loop(cl: dict, path: str, title: str) -> str:
    """Left: the per-step spectral radius of the learned closed loop (histogram) with the DMD's
    and K's radii marked. Right: the eigenvalues of the mean Jacobian and of the DMD on the
    unit circle."""
    from matplotlib.figure import Figure  # lazy heavy dep: only the report's plots need matplotlib

    fig = Figure(figsize=(10, 4))
    ax, ax2 = fig.subplots(1, 2)
    ax.hist(cl["radius"], bins=40, color="tab:blue", alpha=0.8, label="J_t, per step")
    ax.axvline(cl["dmd_spectral_radius"], color="tab:orange", lw=2, label="DMD of the policy's latents")
    ax.axvline(cl["open_loop_spectral_radius"], color="grey", ls="--", label="K alone")
    ax.axvline(1.0, color="k", lw=0.8)
    ax.set(xlabel="spectral radius (1 = the unit circle)", ylabel="steps (count)",
           title="the learned closed loop's radius along the episodes")
    ax.legend(fontsize=7)
    t = np.linspace(0, 2 * np.pi, 200)
    ax2.plot(np.cos(t), np.sin(t), color="k", lw=0.8)
    for eig, style, lab in ((cl["mean_jacobian_eigenvalues"], dict(marker="o", color="tab:blue"), "mean J_t"),
                            (cl["dmd_eigenvalues"], dict(marker="x", color="tab:orange"), "DMD")):
        e = np.asarray(eig, complex)
        ax2.scatter(e.real, e.imag, s=18, label=lab, **style)
    ax2.set(xlabel="Re λ", ylabel="Im λ", title="eigenvalues", aspect="equal")
    ax2.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
