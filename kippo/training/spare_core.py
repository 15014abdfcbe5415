"""The representation's update on the spare core (--spare-core): one seed trains on one core and
leaves the other idle; this puts most of each minibatch's work there, without changing a number.

On each minibatch the update computes the representation's gradient, then PPO's on its
phi_x(x_t) (detached: PPO never updates the representation), then the two clipped Adam steps. The
two halves share nothing but phi_x(x_t). So a forked helper process runs the representation's
half of every minibatch of an iteration (forward, gradient, clip, Adam step) and writes each
minibatch's phi_x(x_t) into shared memory as soon as it has it; this process runs PPO's half of
minibatch k once phi_x(x_t) of k is there, while the helper goes on with k's backward and k+1.

PPO's half is about a third of the representation's, so this process also runs the action
encoder phi_u (a quarter of the representation's arithmetic), which meets the rest only in
phi_u(u) and dL/d phi_u(u) (ActionEncoderPass, below). Per minibatch k:

    this process                               the helper
    phi_u(u_k) -> v ---------------------->   encoder, K/B recursion, decoder, their backward
    phi_u's backward  <-- dL/d phi_u(u_k) --   (then the encoder's backward)
    gradients into the shared buffer ----->   clip over all of them, Adam step
    phi_u(u_{k+1}) (its weights stepped) ->   ...
    PPO's gradient and step on phi_x(x_k)

Both processes run the same functions on the same numbers as the in-process update, and every
gradient lands in the same place of the one flat buffer before the helper clips and steps, so a
run is bit for bit the same with the spare core or without (tests/test_trainer.py). The
representation's parameters, gradients and Adam state live in shared memory
(FlatAdam.share_memory_): the helper writes the weights, this process reads them (phi_u, the
rollout's policy, the CTE, the checkpoints, a resume's restore) in place, when the helper is not
stepping. The split is off (the helper runs phi_u too) under --kernels compiled, whose backward
is one piece, and where no prediction loss needs phi_u.

Off (the in-process update) where it cannot help or cannot be exact: PPO (no representation),
--grad-clip joint (one clip over both halves' gradients), --target-kl (the epochs stop on PPO's
kl, which the helper would run past), a GPU, and by default when the seeds' worker processes
already fill the cores.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from kippo.terms import TERMS, needed, weights_of
from kippo.config import TrainConfig
from kippo.errors import ConfigError
from kippo.run.procs import cores
from kippo.run.supervisor import Channel, Failure, start_worker
from kippo.algo.losses import _mlp_backward, _mlp_forward
from kippo.algo.rollout import HorizonWindows
from kippo.training.minibatch import representation_grad, representation_step


def why_not(cfg: TrainConfig) -> Optional[str]:
    """Why this training cannot use the spare core (None: it can)."""
    if not cfg.learns_representation:
        return f"--algo {cfg.algo} learns no representation loss"
    if cfg.grad_clip == "joint":
        return "--grad-clip joint clips both halves' gradients together"
    if cfg.target_kl is not None:
        return "--target-kl stops the epochs on PPO's kl, which the representation's process would run past"
    if cfg.device != "cpu":
        return f"--device {cfg.device}"
    if sys.platform != "linux":
        return "the helper process is forked, which only Linux does safely here"
    return None


def resolve(cfg: TrainConfig, workers: int) -> str:
    """--spare-core auto/on/off -> on/off for a training on `workers` processes: auto is on when a
    core is free for every worker's helper and nothing rules it out; on where it is ruled out is
    a ConfigError, before any work."""
    reason = why_not(cfg)
    if cfg.spare_core == "on" and reason is not None:
        raise ConfigError(f"--spare-core on: {reason}; drop --spare-core (auto) or say --spare-core off")
    if cfg.spare_core == "off" or reason is not None:
        return "off"
    if cfg.spare_core == "on":
        return "on"
    return "on" if cores() >= 2 * workers else "off"


@dataclass
class ActionEncoderPass:
    """Where the action encoder phi_u runs in the hand-written update (koopman_losses_backward's
    `action_encoder`): `forward` maps the windows' actions u [S, M*H, A] to (phi_u(u) [S, M*H, La],
    the activations `backward` gets), `backward` adds phi_u's weight gradients for dL/d phi_u(u)
    [S, M*H, La]. phi_u meets the rest of the representation only there, so this process runs it
    while the helper runs the rest, on the same numbers."""
    forward: Callable[[torch.Tensor], tuple[torch.Tensor, Optional[list]]]
    backward: Callable[[Optional[list], torch.Tensor], None]

    @staticmethod
    def in_process(model, fast: bool) -> "ActionEncoderPass":
        return ActionEncoderPass(lambda u: _mlp_forward(model.action_encoder, u, fast),
                                 lambda acts, d_v: _mlp_backward(model.action_encoder, acts, d_v, False, fast))


def splits_action_encoder(cfg: TrainConfig) -> bool:
    """Whether this process runs phi_u (see the module's docstring): not compiled, and a
    prediction loss that needs it."""
    need = needed(weights_of(cfg))
    return cfg.kernels != "compiled" and (need["pred_latent"] or need["pred_state"])


class SpareCore:
    """This process's side of the helper. Per iteration: `start` (the windows, every epoch's
    shuffles, the learning rate), then `phi(k)` for each minibatch k in order, then `finish`
    (the representation's loss sums, [len(TERMS), S]). `close` ends the helper."""

    def __init__(self, state):
        cfg = state.cfg
        S, T, H = state.S, cfg.num_steps, cfg.horizon
        d, A, L = state.envs.obs_dim, state.envs.act_dim, state.km.latent_dim
        E, M = cfg.update_epochs, cfg.minibatch_size
        shared = lambda *shape, dtype=torch.float32: torch.zeros(*shape, dtype=dtype).share_memory_()
        state.opt_km.share_memory_()  # the weights, gradients and Adam moments: read here, written there
        self.windows = HorizonWindows(shared(S, T, H + 1, d), shared(S, T, H, A), shared(S, T, H))  # update_batch's
        self.perms = shared(E, S, T, dtype=torch.long)  # every epoch's shuffle, drawn here
        self.y0 = shared(E * (T // M), S, M, L)  # phi_x(x_t) of minibatch k's window starts
        self.sums = shared(len(TERMS), S)
        self.M, self.n_mb = M, E * (T // M)
        self.phi_u = ActionEncoderPass.in_process(state.km, cfg.kernels != "reference")  # run here with the split
        self.split = splits_action_encoder(cfg)
        ctx = mp.get_context("fork")  # the helper inherits the state; nothing is pickled
        self.ready = ctx.Semaphore(0)  # released once per minibatch whose phi_x(x_t) is written
        if self.split:  # phi_u here: its output and its gradient cross, once each per minibatch
            La = state.km.action_encoder.layers[-1].weight.shape[1]
            self.v, self.d_v = shared(S, M * H, La), shared(S, M * H, La)  # phi_u(u_k), dL/d phi_u(u_k)
            self.v_ready, self.dv_ready = ctx.Semaphore(0), ctx.Semaphore(0)
            self.grads_in = ctx.Semaphore(0)  # phi_u's gradients of minibatch k are in the buffer
            self.stepped = ctx.Semaphore(0)  # the helper's step k is done (phi_u's weights are k+1's)
        self._aenc_acts = None
        self._done = None  # the helper's end-of-iteration message, once received
        self.busy = False
        # a worker of kippo.run.supervisor's kind: its errors come back as its last word; Ctrl-C is
        # this process's (which ends it), and it dies with this process
        self.proc, self.conn = start_worker(ctx, _serve, (state, self), "kippo-representation",
                                            stop_on_sigint=False, die_with_parent=True, daemon=True)

    def start(self, windows: HorizonWindows, perms: torch.Tensor, lr: float) -> None:
        self.windows.copy_(windows)
        self.perms.copy_(perms)
        try:
            self.conn.send(lr)
        except (BrokenPipeError, OSError):
            self._check()
            raise
        self.busy = True
        if self.split:
            self._encode_actions(0)

    def phi(self, k: int) -> torch.Tensor:
        """phi_x(x_t) [S, M, L] of minibatch k, once the helper has it; with the split, first
        phi_u's backward of k and its forward of k+1 (once the helper has stepped k)."""
        if self.split:
            self._wait(self.dv_ready)
            with torch.no_grad():
                self.phi_u.backward(self._aenc_acts, self.d_v)
            self.grads_in.release()
            if k + 1 < self.n_mb:
                self._wait(self.stepped)
                self._encode_actions(k + 1)
        self._wait(self.ready)
        return self.y0[k]

    def _encode_actions(self, k: int) -> None:
        """phi_u of minibatch k's window actions, as the helper's rows() gathers them, into v."""
        per_epoch = self.perms.shape[2] // self.M
        start = (k % per_epoch) * self.M
        mb = self.perms[k // per_epoch, :, start:start + self.M]  # [S, M]
        ar = torch.arange(mb.shape[0])[:, None]
        u = self.windows.acts[ar, mb]  # [S, M, H, A]
        with torch.no_grad():
            v, self._aenc_acts = self.phi_u.forward(u.reshape(u.shape[0], -1, u.shape[-1]))  # [S, M*H, La]
        self.v.copy_(v)
        self.v_ready.release()

    def _wait(self, sem) -> None:
        while not sem.acquire(timeout=1.0):
            self._check()

    def finish(self) -> torch.Tensor:
        while self._done is None and not self.conn.poll(1.0):
            self._check()
        msg, self._done = self._done or self._receive(), None
        self._raise_if_error(msg)
        self.busy = False
        return self.sums.clone()

    def _check(self) -> None:
        """Raise the helper's error, if it sent one; keep its "done" for `finish` (a wait that
        timed out on a loaded machine may see it first)."""
        if self._done is None and self.conn.poll():
            self._done = self._receive()
            self._raise_if_error(self._done)
        if not self.proc.is_alive():
            self._died()

    def _receive(self) -> tuple:
        try:
            return self.conn.recv()
        except EOFError:  # it exited without a last word
            self.proc.join(timeout=5)
            self._died()

    def _died(self):
        raise RuntimeError(f"the representation's process (--spare-core) ended with exit code "
                           f"{self.proc.exitcode} mid-update; rerun with --spare-core off to see the error here")

    @staticmethod
    def _raise_if_error(msg: tuple) -> None:
        """A last word other than "done" mid-update: the helper's error (raised as its own
        exception where it pickled, with its traceback in the message's cause), or its end."""
        kind, info = msg
        if kind == "error":
            failure = Failure(0, *info)
            raise failure.as_exception("the representation's process (--spare-core) failed") from \
                RuntimeError(f"in the representation's process (--spare-core):\n{failure.trace}")
        if kind != "done":
            raise RuntimeError(f"the representation's process (--spare-core) ended ({kind}) mid-update")

    def __enter__(self) -> "SpareCore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=0 if self.busy else 5)  # busy: it may wait on this process forever
        if self.proc.is_alive():  # mid-iteration (Ctrl-C, an error here): its work is not wanted
            self.proc.terminate()
            self.proc.join()
        self.conn.close()


def _serve(channel: Channel, state, shared: SpareCore) -> None:
    """The helper: the representation's half of every minibatch, as kippo.training.loop.update
    runs it in-process (the same calls in the same order). An error ends it, as the supervisor's
    workers end: their last word carries it to the parent."""
    torch.set_num_threads(state.cfg.torch_threads)
    cfg, S, T, M = state.cfg, state.S, state.cfg.num_steps, state.cfg.minibatch_size
    action_encoder = None
    if shared.split:  # phi_u runs in the parent (the module's docstring)
        def encode_actions(u):
            shared.v_ready.acquire()
            return shared.v, None

        def action_encoder_backward(_, d_v):
            shared.d_v.copy_(d_v)
            shared.dv_ready.release()
        action_encoder = ActionEncoderPass(encode_actions, action_encoder_backward)
    n_mb = cfg.update_epochs * (T // M)
    while True:
        try:
            lr = channel.recv()
        except EOFError:  # the parent is gone
            return
        if lr is None:
            return
        state.opt_km.param_groups[0]["lr"] = lr
        sums = torch.zeros(len(TERMS), S)
        k = 0
        for epoch in range(cfg.update_epochs):
            for start in range(0, T, M):
                windows = shared.windows.rows(shared.perms[epoch, :, start:start + M])
                shared.y0[k].copy_(representation_grad(state, windows, sums, action_encoder))
                shared.ready.release()
                if shared.split:
                    shared.grads_in.acquire()
                representation_step(state)
                if shared.split and k + 1 < n_mb:
                    shared.stepped.release()
                k += 1
        shared.sums.copy_(sums)
        channel.send("done")
