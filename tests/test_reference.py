"""The trainer is held to kippo/algo/reference.py, KIPPO's update written as CleanRL would write
it (plain nn.Module, autograd, torch.optim.Adam): from the same weights and the same minibatches
of a real rollout, the engine's losses, gradients and updated weights equal the reference's,
minibatch by minibatch and over a whole iteration, within float32 rounding.

Measured (a real Hopper rollout, one seed, 2 epochs x 4 minibatches; AMD EPYC Zen 5): losses
within 2e-6 (relative, floor 1e-2), gradients within 7e-7 of their norm, weights within 4e-6 of
their norm after each step and 9e-7 after the whole iteration, where 1 % more weight on one loss
moves them by 1e-2. They differ at all only because the engine's hand-written backward, fused
kernels and flat Adam buffer sum in another order than autograd and torch.optim.Adam; the
assertions leave ~10x of room."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from kippo.algo import reference as ref
from kippo.algo.inference import NumpyPolicy
from kippo.algo.rollout import RolloutStorage, compute_gae
from kippo.algo.state import build_state
from kippo.config import TrainConfig
from kippo.envs import check_env_id, control_dt
from kippo.training.loop import collect_rollout, update
from kippo.training.minibatch import clip_and_step, ppo_grad, representation_grad, shuffle, update_batch


def _engine(tmp_path, env_id="Hopper-v4", **kw):
    """A trainer state (one seed) after one real rollout: (state, storage, advantages, returns)."""
    cfg = TrainConfig(**{**dict(env_id=env_id, algo="kippo", seed=3, num_steps=256, num_minibatches=4, update_epochs=2,
                                progress=False, track_tensorboard=False), **kw}).resolve()
    probe = check_env_id(env_id)
    state = build_state(cfg, [str(tmp_path / "s3")], control_dt(probe))
    probe.close()
    storage = RolloutStorage(1, cfg.num_steps, state.envs.obs_dim, state.envs.act_dim)
    policy = NumpyPolicy(state.ac, state.km)
    policy.refresh()
    collect_rollout(state, storage, policy)
    adv, rets = compute_gae(storage.rewards, storage.values, storage.dones, policy.value(state.next_obs),
                            state.next_done, cfg.gamma, cfg.gae_lambda)
    return state, storage, adv, rets


def _linears(seq: torch.nn.Sequential) -> list[torch.nn.Linear]:
    return [m for m in seq if isinstance(m, torch.nn.Linear)]


def _pairs(state, agent: ref.Agent, rep: ref.Representation):
    """(engine parameter [1, ...], reference parameter) pairs, every parameter of both networks."""
    out = []
    for eng, mine in ((state.ac.critic, agent.critic), (state.ac.actor_mean, agent.actor_mean),
                      (state.km.encoder, rep.encoder), (state.km.decoder, rep.decoder),
                      (state.km.action_encoder, rep.action_encoder)):
        for a, b in zip(eng.layers, _linears(mine), strict=True):
            out += [(a.weight, b.weight), (a.bias, b.bias)]
    return out + [(state.ac.actor_logstd, agent.actor_logstd), (state.km.K, rep.K), (state.km.B, rep.B)]


def _reference_from(state):
    """The reference networks with the engine's weights (trial 0), and fresh Adam optimisers
    (the engine's are fresh too: this is the first update)."""
    cfg = state.cfg
    agent = ref.Agent(cfg.latent_dim, state.envs.act_dim)
    rep = ref.Representation(state.envs.obs_dim, state.envs.act_dim, cfg.latent_dim, cfg.latent_action_dim,
                             cfg.hidden_size, cfg.hidden_layers)
    with torch.no_grad():
        for eng, mine in _pairs(state, agent, rep):
            mine.copy_(eng[0].reshape(mine.shape))
    return agent, rep, *ref.optimisers(agent, rep, cfg)


def _minibatch(mb) -> ref.Minibatch:
    """The engine's minibatch (trial 0) as the reference's."""
    w = mb.windows
    return ref.Minibatch(mb.obs[0], mb.actions[0], mb.logprobs[0], mb.advantages[0], mb.returns[0], mb.values[0],
                         w.states[0], w.acts[0], w.mask[0])


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / max(float(b.double().norm()), 1e-12))


def _minibatches(state, batch, rngs):
    """Every (epoch, start) minibatch of the engine's update, from copies of its shuffle generators."""
    cfg = state.cfg
    probe = copy.copy(state)
    probe.np_rngs = rngs
    for epoch in range(cfg.update_epochs):
        perm = shuffle(probe)
        for start in range(0, cfg.num_steps, cfg.minibatch_size):
            yield batch.rows(perm[:, start:start + cfg.minibatch_size], epoch, start)


@pytest.mark.parametrize("env_id", ["Hopper-v4", "kippo/LinearSystem-v0"])
def test_each_minibatch_gives_the_references_losses_gradients_and_weights(tmp_path, env_id):
    state, storage, adv, rets = _engine(tmp_path, env_id)
    agent, rep, opt_ac, opt_km = _reference_from(state)
    batch = update_batch(state, storage, adv, rets)
    worst = {"loss": 0.0, "grad": 0.0, "weight": 0.0}
    for mb in _minibatches(state, batch, copy.deepcopy(state.np_rngs)):
        # the engine's minibatch, as kippo.training.loop.update runs it
        sums = torch.zeros(3, 1)
        x = representation_grad(state, mb.windows, sums)
        pt = ppo_grad(state, x, mb)
        grads = [a.grad[0].clone() for a, _ in _pairs(state, agent, rep)]
        # the reference's, its gradients read before its step
        m = _minibatch(mb)
        opt_km.zero_grad()
        opt_ac.zero_grad()
        terms = ref.representation_losses(rep, m.states, m.acts, m.mask)
        cfg = state.cfg
        (cfg.w_rec * terms["rec"] + cfg.w_pred_latent * terms["pred_latent"]
         + cfg.w_pred_state * terms["pred_state"]).backward()
        loss, ppo = ref.ppo_loss(agent, terms["y0"].detach(), m, cfg.clip_coef, cfg.ent_coef, cfg.vf_coef)
        loss.backward()
        for got, want in ((sums[0, 0], terms["rec"]), (sums[1, 0], terms["pred_latent"]),
                          (sums[2, 0], terms["pred_state"]), (pt.pg_loss[0], ppo["pg_loss"]),
                          (pt.v_loss[0], ppo["v_loss"]), (pt.entropy[0], ppo["entropy"])):
            # relative, with a floor: PPO's clipped surrogate is a mean of terms of both signs, often ~1e-3
            diff = abs(float(got.detach()) - float(want.detach()))
            worst["loss"] = max(worst["loss"], diff / (abs(float(want.detach())) + 1e-2))
        for g, (_, p) in zip(grads, _pairs(state, agent, rep)):
            worst["grad"] = max(worst["grad"], _rel(g.reshape(p.shape), p.grad))
        # both steps
        clip_and_step(state)
        torch.nn.utils.clip_grad_norm_(rep.parameters(), cfg.koopman_max_grad_norm)
        torch.nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
        opt_km.step()
        opt_ac.step()
        for a, p in _pairs(state, agent, rep):
            worst["weight"] = max(worst["weight"], _rel(a[0].reshape(p.shape), p.detach()))
    print(env_id, {k: f"{v:.1e}" for k, v in worst.items()})
    assert worst["loss"] < 1e-5 and worst["grad"] < 1e-4 and worst["weight"] < 1e-5, worst


def test_a_whole_iteration_of_the_engine_equals_the_references_update(tmp_path):
    """kippo.training.loop.update (2 epochs x 4 minibatches, the default hand-written gradients
    and fast kernels) against reference.update over the same minibatches; and the comparison sees
    the algorithm: the reference with w3 (L_pred-ss) 1 % higher is 100x outside the tolerance."""
    import dataclasses

    state, storage, adv, rets = _engine(tmp_path)
    agent, rep, opt_ac, opt_km = _reference_from(state)
    other = _reference_from(state)
    rngs = copy.deepcopy(state.np_rngs)
    batch = update_batch(state, storage, adv, rets)
    mbs = [_minibatch(mb) for mb in _minibatches(state, batch, rngs)]
    before = [float(p.detach().norm()) for _, p in _pairs(state, agent, rep)]
    update(state, storage, adv, rets)
    out = ref.update(agent, rep, opt_ac, opt_km, mbs, state.cfg)
    ref.update(*other, mbs, dataclasses.replace(state.cfg, w_pred_state=1.01 * state.cfg.w_pred_state))
    assert len(out) == 8 and all(np.isfinite(float(v)) for o in out for v in o.values())

    def worst(a_rep) -> float:
        return max(_rel(a[0].reshape(p.shape), p.detach()) for a, p in _pairs(state, a_rep[0], a_rep[1]))
    moved = max(abs(float(p.detach().norm()) - b) / max(b, 1e-12) for (_, p), b in zip(_pairs(state, agent, rep), before))
    print(f"whole iteration: weights within {worst((agent, rep)):.1e}; with w3 1 % off: {worst(other):.1e}")
    assert moved > 1e-4  # the iteration moved the weights: the comparison is not of two copies at rest
    assert worst((agent, rep)) < 1e-5
    assert worst(other) > 1e-3
