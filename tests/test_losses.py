"""Loss maths against hand-computed values on tiny tensors, window masks on a known done
pattern, and gradient isolation between the policy and the representation."""

import math

import numpy as np
import pytest
import torch

from kippo.algo.losses import koopman_losses, ppo_loss
from kippo.algo.networks import ActorCritic, KoopmanModel, trial_generators
from kippo.algo.rollout import build_windows, compute_gae


def linear_model(enc=2.0, dec=0.25, act=1.0, K=0.5, B=1.0) -> KoopmanModel:
    """1-d linear model: y = enc*x, x_hat = dec*y, v = act*u, y' = K y + B v."""
    km = KoopmanModel(1, 1, 1, 1, 1, hidden_layers=0)
    with torch.no_grad():
        for mlp, w in ((km.encoder, enc), (km.decoder, dec), (km.action_encoder, act)):
            mlp.layers[0].weight.fill_(w)
            mlp.layers[0].bias.zero_()
        km.K.fill_(K)
        km.B.fill_(B)
    return km


def window(states, actions, mask):
    s = torch.tensor(states, dtype=torch.float32).view(1, -1, len(states[0]), 1)
    a = torch.tensor(actions, dtype=torch.float32).view(1, -1, len(actions[0]), 1)
    m = torch.tensor(mask, dtype=torch.float32).view(1, -1, len(mask[0]))
    return s, a, m


def test_koopman_losses_hand_computed():
    # x = (1, 2, 3), u = (1, -1): y0 = 2; y1 = 0.5*2 + 1 = 2; y2 = 0.5*2 - 1 = 0
    # targets phi(x1) = 4, phi(x2) = 6; decoded x1_hat = 0.5, x2_hat = 0
    km = linear_model()
    s, a, m = window([[1.0, 2.0, 3.0]], [[1.0, -1.0]], [[1.0, 1.0]])
    t = koopman_losses(km, s, a, m)
    assert t["rec"].item() == pytest.approx((0.5 - 1.0) ** 2)
    assert t["pred_latent"].item() == pytest.approx(((2 - 4) ** 2 + (0 - 6) ** 2) / 2)
    assert t["pred_state"].item() == pytest.approx(((0.5 - 2) ** 2 + (0 - 3) ** 2) / 2)
    assert t.total({"rec": 0.75, "pred_latent": 0.1, "pred_state": 0.5}).item() == pytest.approx(0.75 * 0.25 + 0.1 * 20 + 0.5 * 5.625)


def test_masked_steps_contribute_nothing_and_batch_mean_divides_by_batch():
    km = linear_model()
    # second window: its episode ended after the first step; x2 is garbage that must not count
    s, a, m = window([[1.0, 2.0, 3.0], [1.0, 2.0, 1e6]], [[1.0, -1.0], [1.0, 123.0]], [[1, 1], [1, 0]])
    t = koopman_losses(km, s, a, m)
    assert t["pred_latent"].item() == pytest.approx((20 + (2 - 4) ** 2 / 2) / 2)
    assert t["pred_state"].item() == pytest.approx((5.625 + (0.5 - 2) ** 2 / 2) / 2)


def test_build_windows_known_done_pattern():
    T, H = 6, 3
    obs = torch.arange(T, dtype=torch.float32).view(1, T, 1)
    next_obs = 100 + torch.arange(T, dtype=torch.float32).view(1, T, 1)  # "real next obs" of step t
    actions = 10 + torch.arange(T, dtype=torch.float32).view(1, T, 1)
    ended = torch.tensor([[0, 1, 0, 0, 0, 0]], dtype=torch.float32)  # transition 1 ends an episode
    w = build_windows(obs, next_obs, actions, ended, H)
    states, acts, mask = w.states, w.acts, w.mask
    assert states.shape == (1, T, H + 1, 1) and acts.shape == (1, T, H, 1) and mask.shape == (1, T, H)
    expected = [[1, 1, 0], [1, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0]]
    assert mask[0].tolist() == expected
    # window 0: x0 = obs[0], then the real next observations 100, 101 (the terminal obs, not a reset)
    assert states[0, 0, :, 0].tolist()[:3] == [0, 100, 101]
    assert acts[0, 2, :, 0].tolist() == [12, 13, 14]
    # past the rollout's edge: zero-filled and masked
    assert states[0, 5, 2:, 0].tolist() == [0, 0] and mask[0, 5, 1:].tolist() == [0, 0]


def _agent_with_constant_heads(value=1.0):
    ac = ActorCritic(1, 3, 1, trial_generators([0]))
    with torch.no_grad():
        ac.actor_mean.layers[-1].weight.zero_()
        ac.actor_mean.layers[-1].bias.zero_()
        ac.critic.layers[-1].weight.zero_()
        ac.critic.layers[-1].bias.fill_(value)
    return ac


def test_ppo_loss_hand_computed():
    ac = _agent_with_constant_heads(1.0)  # mean 0, log-std 0, value 1
    c = 0.5 * math.log(2 * math.pi)
    actions = torch.tensor([[[0.0], [1.0]]])
    new_logprob = torch.tensor([[-c, -0.5 - c]])
    ratio = torch.tensor([[1.5, 0.5]])
    old_logprob = new_logprob - ratio.log()
    t = ppo_loss(ac, torch.zeros(1, 2, 3), actions, old_logprob, torch.tensor([[1.0, -1.0]]),
                 torch.tensor([[2.0, 0.0]]), torch.tensor([[0.5, 1.5]]), clip_coef=0.2)
    # normalised advantages +-1/sqrt(2); clipped ratios 1.2 and 0.8 win the max
    assert t.pg_loss.item() == pytest.approx(((-1.2 + 0.8) / math.sqrt(2)) / 2, rel=1e-5)
    # value clipped to old +- 0.2: (0.7 - 2)^2 = (1.3 - 0)^2 = 1.69 beats the unclipped 1
    assert t.v_loss.item() == pytest.approx(0.5 * 1.69, rel=1e-5)
    assert t.entropy.item() == pytest.approx(0.5 + c, rel=1e-6)
    assert t.approx_kl.item() == pytest.approx(((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2, rel=1e-5)
    assert t.clipfrac.item() == 1.0
    assert t.total(0.0, 0.5).item() == pytest.approx(t.pg_loss.item() + 0.5 * 0.845, rel=1e-5)


def test_rpo_noise_shifts_the_mean_in_the_update():
    ac = _agent_with_constant_heads()
    c = 0.5 * math.log(2 * math.pi)  # old log-prob of action 0 under N(0, 1)
    args = (torch.zeros(1, 1, 3), torch.zeros(1, 1, 1), torch.full((1, 1), -c), torch.ones(1, 1), torch.ones(1, 1),
            torch.ones(1, 1))
    plain = ppo_loss(ac, *args, clip_coef=0.2, norm_adv=False)
    shifted = ppo_loss(ac, *args, clip_coef=0.2, norm_adv=False, rpo_noise=torch.full((1, 1, 1), 0.5))
    # log-prob of action 0 under N(0.5, 1) is lower by 0.125: ratio exp(-0.125)
    assert shifted.approx_kl.item() == pytest.approx(math.exp(-0.125) - 1 + 0.125, rel=1e-5)
    assert plain.approx_kl.item() == 0.0


def test_gae_matches_cleanrl_loop():
    rng = np.random.default_rng(0)
    T = 7
    r, v, d = rng.normal(size=(1, T)).astype(np.float32), rng.normal(size=(1, T)).astype(np.float32), \
        (rng.random((1, T)) < 0.3).astype(np.float32)
    nv, nd = np.array([0.7], np.float32), np.array([True])
    adv, ret = compute_gae(r, v, d, nv, nd, 0.99, 0.95)
    # CleanRL's loop, scalar by scalar
    last = 0.0
    ref = np.zeros(T)
    for t in reversed(range(T)):
        nnt, nval = (1.0 - float(nd[0]), nv[0]) if t == T - 1 else (1.0 - d[0, t + 1], v[0, t + 1])
        delta = r[0, t] + 0.99 * nval * nnt - v[0, t]
        last = delta + 0.99 * 0.95 * nnt * last
        ref[t] = last
    np.testing.assert_allclose(adv[0], ref, rtol=1e-5)
    np.testing.assert_allclose(ret[0], ref + v[0], rtol=1e-5)


def _real_minibatch(tmp_path, env_id: str = "Hopper-v4", seeds=(1, 2), **kw):
    """A trainer state after one real rollout, and its first shuffled minibatch, gathered as the
    trainer gathers it."""
    from kippo.config import TrainConfig
    from kippo.envs import check_env_id, control_dt
    from kippo.algo.inference import NumpyPolicy
    from kippo.algo.rollout import RolloutStorage, compute_gae
    from kippo.algo.state import build_state
    from kippo.training.loop import collect_rollout
    from kippo.training.minibatch import update_batch
    cfg = TrainConfig(**{**dict(env_id=env_id, algo="kippo", seeds=list(seeds), num_steps=64, num_minibatches=4,
                                update_epochs=1, hidden_size=32, progress=False, track_tensorboard=False), **kw}).resolve()
    probe = check_env_id(env_id)
    state = build_state(cfg, [str(tmp_path / f"s{s}") for s in seeds], control_dt(probe))
    probe.close()
    storage = RolloutStorage(state.S, cfg.num_steps, state.envs.obs_dim, state.envs.act_dim)
    policy = NumpyPolicy(state.ac, state.km)
    policy.refresh()
    collect_rollout(state, storage, policy)
    adv, rets = compute_gae(storage.rewards, storage.values, storage.dones, policy.value(state.next_obs),
                            state.next_done, cfg.gamma, cfg.gae_lambda)
    batch = update_batch(state, storage, adv, rets)
    perm = torch.stack([torch.randperm(cfg.num_steps, generator=torch.Generator().manual_seed(0))] * state.S)
    return state, batch.rows(perm[:, :cfg.minibatch_size], 0, 0)


def _autograd_grads(state, mb, encoder_graph: bool = False):
    """What the trainer's minibatch steps compute by hand, by autograd through the same forward
    (kippo.algo.losses.koopman_losses / ppo_loss), into the same flat buffers: the representation's
    terms [3, S], the policy's input, PPO's terms. encoder_graph (control ppo_encoder): PPO's
    gradient goes back through phi_x, as one network."""
    from kippo.algo.losses import encoder_forward
    from kippo.terms import TERMS, needed, weights_of
    cfg, fast = state.cfg, state.cfg.kernels != "reference"
    state.opt_km.zero_grad()
    state.opt_ac.zero_grad()
    sums = torch.zeros(len(TERMS), state.S)
    if encoder_graph:
        x = encoder_forward(state.km, mb.obs, fast)[0]
    else:
        w, weights = mb.windows, weights_of(cfg)
        kt = koopman_losses(state.km, w.states, w.acts, w.mask, needed(weights), fast=fast)
        kt.total(weights).sum().backward()  # trials are independent: the sum's gradient is each one's
        sums += torch.stack([kt[t.name].detach() for t in TERMS])
        x = kt.y0.detach()
    pt = ppo_loss(state.ac, x, mb.actions, mb.logprobs, mb.advantages, mb.returns, mb.values, clip_coef=cfg.clip_coef,
                  norm_adv=cfg.norm_adv, clip_vloss=cfg.clip_vloss, rpo_noise=mb.rpo_noise)
    pt.total(cfg.ent_coef, cfg.vf_coef).sum().backward()
    return sums, x.detach(), pt


def test_gradient_isolation_both_ways_on_the_trainers_path(tmp_path):
    """On a real Hopper minibatch, through the trainer's own steps (and by autograd through the
    same forward): the representation's gradient touches only its optimiser's buffer, and PPO's
    (on phi_x(x), detached) only the actor-critic's."""
    from kippo.training.minibatch import ppo_grad, representation_grad
    state, mb = _real_minibatch(tmp_path)
    state.opt_ac.zero_grad()
    sums = torch.zeros(3, state.S)
    x = representation_grad(state, mb.windows, sums)
    assert not x.requires_grad and torch.all(state.opt_ac.grad == 0), "the representation's loss reached the actor-critic"
    km_grad = state.opt_km.grad.clone()
    assert (km_grad.abs().sum(1) > 0).all()
    ppo_grad(state, x, mb)
    assert torch.equal(state.opt_km.grad, km_grad), "PPO's loss reached the representation"
    assert (state.opt_ac.grad.abs().sum(1) > 0).all()
    # autograd: the representation's buffer holds its own loss's gradient only, the actor-critic's PPO's
    _autograd_grads(state, mb)
    torch.testing.assert_close(state.opt_km.grad, km_grad, rtol=1e-4, atol=1e-6)


def test_manual_gradients_equal_autograd_on_a_real_hopper_minibatch(tmp_path):
    """The trainer's hand-written gradients and autograd's through the same forward give the same
    terms and the same gradients on a real Hopper minibatch, per trial."""
    from kippo.training.minibatch import ppo_grad, representation_grad
    state, mb = _real_minibatch(tmp_path)
    sums = torch.zeros(3, state.S)
    x1 = representation_grad(state, mb.windows, sums)
    p1 = ppo_grad(state, x1, mb)
    s1, k1, a1 = sums, state.opt_km.grad.clone(), state.opt_ac.grad.clone()
    s2, x2, p2 = _autograd_grads(state, mb)
    k2, a2 = state.opt_km.grad.clone(), state.opt_ac.grad.clone()
    torch.testing.assert_close(s1, s2, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(x1, x2, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(p1.pg_loss, p2.pg_loss, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(k1, k2, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(a1, a2, rtol=1e-4, atol=1e-6)
    assert k1.abs().max() > 1e-3 and a1.abs().max() > 1e-3  # gradients that say something


def test_flat_adam_equals_torch_adam_and_clipping_bit_for_bit_and_resumes_from_its_slices():
    """kippo.algo.optim.FlatAdam (parameters in one padded buffer, torch's fused kernel called once):
    the same numbers as torch.optim.Adam(fused=True) with clip_grad_norm_, per trial, and the same
    again after its state went through the checkpoint's per-trial slices."""
    from kippo.algo.networks import BMLP
    from kippo.algo.optim import FlatAdam

    torch.manual_seed(0)
    S, sizes = 3, [5, 7, 3]
    net = BMLP(S, sizes)
    for layer in net.layers:
        torch.nn.init.normal_(layer.weight)
        torch.nn.init.normal_(layer.bias)
    refs = []
    for s in range(S):  # trial s as a plain torch.nn network with torch's optimiser
        ref = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 3))
        with torch.no_grad():
            ref[0].weight.copy_(net.layers[0].weight[s]); ref[0].bias.copy_(net.layers[0].bias[s])
            ref[2].weight.copy_(net.layers[1].weight[s]); ref[2].bias.copy_(net.layers[1].bias[s])
        refs.append((ref, torch.optim.Adam(ref.parameters(), lr=3e-3, eps=1e-5, fused=True)))
    opt = FlatAdam(net, lr=3e-3, eps=1e-5)
    xs = torch.randn(10, S, 6, 5)

    def step_all(net, opt, x, lr):
        opt.param_groups[0]["lr"] = lr
        opt.zero_grad()
        (net(x) ** 2).sum().backward()
        opt.clip_grad_norm_per_trial_(2.0)
        opt.step()
        for s, (ref, ropt) in enumerate(refs):
            ropt.param_groups[0]["lr"] = lr
            ropt.zero_grad()
            (ref(x[s]) ** 2).sum().backward()
            torch.nn.utils.clip_grad_norm_(ref.parameters(), 2.0)
            ropt.step()

    def same():
        for s, (ref, _) in enumerate(refs):
            torch.testing.assert_close(net.layers[0].weight[s], ref[0].weight, rtol=1e-6, atol=1e-7)
            torch.testing.assert_close(net.layers[1].bias[s], ref[2].bias, rtol=1e-6, atol=1e-7)

    for i, x in enumerate(xs[:5]):
        step_all(net, opt, x, 3e-3 * (1 - i / 10))
    same()
    slices = [opt.state_slice(s) for s in range(S)]
    assert slices[0]["step"] == 5.0 and set(slices[0]["exp_avg"]) == {n for n, _ in net.named_parameters()}
    assert tuple(slices[0]["exp_avg"]["layers.0.weight"].shape) == (7, 5)
    # a fresh network and optimiser restored from the slices continues identically
    net2 = BMLP(S, sizes)
    net2.load_state_dict(net.state_dict())
    opt2 = FlatAdam(net2, lr=3e-3, eps=1e-5)
    opt2.load_slices(slices)
    for i, x in enumerate(xs[5:], start=5):
        for n_, o_ in ((net, opt), (net2, opt2)):
            o_.param_groups[0]["lr"] = 3e-3 * (1 - i / 10)
            o_.zero_grad()
            (n_(x) ** 2).sum().backward()
            o_.clip_grad_norm_per_trial_(2.0)
            o_.step()
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)
    assert float(opt2.step_count) == 10.0


@pytest.mark.parametrize("hidden_layers, horizon, weights, obs_dim", [
    (2, 3, (0.75, 0.1, 0.5), 5),
    (1, 1, (0.75, 0.1, 0.5), 1),  # one-output decoder head; H = 1
    (0, 2, (0.3, 0.0, 0.7), 4),  # linear maps; no latent prediction loss
    (2, 4, (0.5, 0.2, 0.0), 3),  # no state prediction loss
    (2, 2, (1.0, 0.0, 0.0), 3),  # reconstruction only
])
def test_hand_written_koopman_gradients_equal_autograd(hidden_layers, horizon, weights, obs_dim):
    """koopman_losses_backward's terms equal koopman_losses', and its gradients equal autograd's
    through koopman_losses, for every parameter, trial by trial (masks with ended episodes)."""
    from kippo.algo.losses import koopman_losses_backward

    S, M, A, L = 2, 6, 2, 4
    gens = trial_generators([3, 4])
    ref = KoopmanModel(S, obs_dim, A, L, 3, hidden_layers, 8, gens)
    ours = KoopmanModel(S, obs_dim, A, L, 3, hidden_layers, 8)
    ours.load_state_dict(ref.state_dict())
    with torch.no_grad():  # B starts at zero: give it values so its gradient paths are exercised
        for m in (ref, ours):
            m.B.copy_(torch.linspace(-1, 1, m.B.numel()).view_as(m.B))
    g = torch.Generator().manual_seed(0)
    states = torch.randn(S, M, horizon + 1, obs_dim, generator=g)
    acts = torch.randn(S, M, horizon, A, generator=g)
    mask = (torch.rand(S, M, horizon, generator=g) > 0.3).float()
    from kippo.terms import needed
    weights = dict(zip(("rec", "pred_latent", "pred_state"), weights))
    t_ref = koopman_losses(ref, states, acts, mask, needed(weights))
    t_ref.total(weights).sum().backward()
    for p in ours.parameters():
        p.grad = torch.zeros_like(p)
    t_ours = koopman_losses_backward(ours, states, acts, mask, weights)
    for name in ("rec", "pred_latent", "pred_state"):
        torch.testing.assert_close(t_ours[name], t_ref[name].detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(t_ours.y0, t_ref.y0.detach(), rtol=1e-5, atol=1e-6)
    for (name, p_ref), p in zip(ref.named_parameters(), ours.parameters()):
        expected = p_ref.grad if p_ref.grad is not None else torch.zeros_like(p)  # unused: no gradient
        torch.testing.assert_close(p.grad, expected, rtol=1e-4, atol=1e-6, msg=name)
    assert float(ours.encoder.layers[0].weight.grad.abs().max()) > 0


@pytest.mark.parametrize("norm_adv, clip_vloss, rpo, ent_coef", [
    (True, True, False, 0.0), (False, True, True, 0.01), (True, False, False, 0.0), (False, False, True, 0.1)])
def test_hand_written_ppo_gradients_equal_autograd(norm_adv, clip_vloss, rpo, ent_coef):
    """ppo_loss_backward's terms equal ppo_loss', and its gradients equal autograd's, with ratios
    and values on both sides of the clip range (and exactly at the clip's edge)."""
    from kippo.algo.losses import ppo_loss_backward

    S, M, d, A = 2, 16, 5, 3
    ref = ActorCritic(S, d, A, trial_generators([5, 6]))
    ours = ActorCritic(S, d, A)
    ours.load_state_dict(ref.state_dict())
    with torch.no_grad():
        for m in (ref, ours):
            m.actor_logstd.copy_(torch.tensor([-0.3, 0.1, 0.4]).expand_as(m.actor_logstd))
            for layer in m.actor_mean.layers:  # CleanRL's 0.01 head gain makes ratios ~1: spread them
                layer.weight.mul_(3.0)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(S, M, d, generator=g)
    actions = torch.randn(S, M, A, generator=g)
    with torch.no_grad():
        mean, logstd = ref.dist_params(x)
        lp = ref.log_prob(actions, mean, logstd)
        v = ref.get_value(x)
    old_lp = lp + 0.4 * torch.randn(S, M, generator=g)  # ratios from ~0.5 to ~2: clipped and not
    old_lp[0, 0] = lp[0, 0] - torch.log(torch.tensor(1.2))  # a ratio on the clip's edge (up to rounding)
    adv = torch.randn(S, M, generator=g) + 0.3
    rets = v + torch.randn(S, M, generator=g)
    old_v = v + 0.3 * torch.randn(S, M, generator=g)
    noise = 0.5 * torch.rand(S, M, A, generator=g) - 0.25 if rpo else None
    kw = dict(clip_coef=0.2, norm_adv=norm_adv, clip_vloss=clip_vloss, rpo_noise=noise)
    t_ref = ppo_loss(ref, x, actions, old_lp, adv, rets, old_v, **kw)
    t_ref.total(ent_coef, 0.5).sum().backward()
    for p in ours.parameters():
        p.grad = torch.zeros_like(p)
    t_ours = ppo_loss_backward(ours, x, actions, old_lp, adv, rets, old_v, ent_coef=ent_coef, vf_coef=0.5, **kw)
    assert 0.0 < float(t_ref.clipfrac.mean()) < 1.0
    for name in ("pg_loss", "v_loss", "entropy", "old_approx_kl", "approx_kl", "clipfrac"):
        torch.testing.assert_close(getattr(t_ours, name), getattr(t_ref, name).detach(), rtol=1e-5, atol=1e-6)
    for (name, p_ref), p in zip(ref.named_parameters(), ours.parameters()):
        torch.testing.assert_close(p.grad, p_ref.grad, rtol=1e-4, atol=1e-6, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("kernels", ["fast", pytest.param("compiled", marks=pytest.mark.slow)])
def test_fast_kernels_agree_with_the_reference_on_a_real_hopper_minibatch(tmp_path, kernels):
    """--kernels fast / compiled (kippo.algo.kernels) against --kernels reference on a real Hopper
    minibatch at the trainer's sizes (2 x 128 networks, 64 windows of H = 3): every loss term and
    phi_x(x_t) within 1e-5 relative, and each parameter's gradient within 1e-5 of its norm
    (elementwise within 1e-5 of its largest entry)."""
    from kippo.training.minibatch import representation_grad
    got = {}
    for k in ("reference", kernels):
        state, mb = _real_minibatch(tmp_path / k, kernels=k, seeds=(1,), hidden_size=128, num_steps=2048,
                                    num_minibatches=32)
        sums = torch.zeros(3, state.S)
        y0 = representation_grad(state, mb.windows, sums)
        got[k] = (sums, y0, {n: p.grad.clone() for n, p in state.km.named_parameters()})
    (s_ref, y_ref, g_ref), (s, y, g) = got["reference"], got[kernels]
    assert not torch.equal(s, s_ref) or not torch.equal(y, y_ref), "the fast kernels computed the reference's bits"
    torch.testing.assert_close(s, s_ref, rtol=1e-5, atol=0)
    assert float((y - y_ref).norm() / y_ref.norm()) < 1e-5
    for name, ref in g_ref.items():
        assert float((g[name] - ref).norm()) <= 1e-5 * float(ref.norm()), name
        assert float((g[name] - ref).abs().max()) <= 1e-5 * float(ref.abs().max()), name


def test_fast_tanh_error_over_the_float32_range():
    """The fast tanh (2 sigmoid(2z) - 1) against float64's, over 1M float32 values of both signs:
    its error is absolute, under 2.5e-7 everywhere and within 32 ulps where |tanh| >= 1/16 (near
    0 it is many ulps: tanh(z) ~ z is below the ulp of 1 there); torch.tanh is within 1 ulp."""
    from kippo.algo import kernels
    fast, ref = kernels.tanh_errors(True), kernels.tanh_errors(False)
    assert fast["max_abs"] < 2.5e-7 and fast["max_ulps_where_abs_ge_1_16"] < 32
    assert fast["max_ulps"] > 1e3  # as documented: near 0 the error is large in ulps
    assert ref["max_ulps"] <= 1.0
    z = torch.linspace(-30, 30, 10001)
    assert torch.all(kernels.tanh(z, True).abs() <= 1.0)  # saturates, no overflow


def test_the_architecture_control_trains_the_encoder_by_ppos_gradient_by_hand_as_autograd(tmp_path):
    """Control ppo_encoder (kippo.algorithms): PPO's gradient through phi_x reaches the encoder
    (and nothing else of the representation); the hand-written path equals autograd's, and the
    encoder's gradient equals autograd's through encoder + PPO as one network."""
    from kippo.training.minibatch import control_input, ppo_grad
    st, mb = _real_minibatch(tmp_path, algo="ppo_encoder")
    x, acts = control_input(st, mb)
    assert acts is not None and not x.requires_grad
    ppo_grad(st, x, mb, acts)
    k1, a1 = st.opt_km.grad.clone(), st.opt_ac.grad.clone()
    _autograd_grads(st, mb, encoder_graph=True)
    k2, a2 = st.opt_km.grad.clone(), st.opt_ac.grad.clone()
    torch.testing.assert_close(k1, k2, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(a1, a2, rtol=1e-4, atol=1e-6)
    enc = {id(p) for p in st.km.encoder.parameters()}
    for name, p in st.km.named_parameters():
        moved = p.grad.abs().sum() > 0
        assert moved == (id(p) in enc), f"{name}: {'a' if moved else 'no'} gradient"


def test_the_random_features_control_leaves_the_representation_untouched(tmp_path):
    from kippo.training.minibatch import control_input, ppo_grad
    state, mb = _real_minibatch(tmp_path, algo="ppo_random_encoder")
    state.opt_km.zero_grad()
    x, acts = control_input(state, mb)
    assert acts is None and not x.requires_grad
    ppo_grad(state, x, mb, acts)
    assert torch.all(state.opt_km.grad == 0) and (state.opt_ac.grad.abs().sum(1) > 0).all()
