"""The one completeness check every reader gets: the layout of kippo.checkpoint.format,
complete and consistent, and env ids that would import a module refused unless allowed."""

from __future__ import annotations

import dataclasses
import math
import typing

import torch

from kippo.algo.networks import ActorCritic, KoopmanModel
from kippo.algorithms import ALGORITHMS
from kippo.checkpoint.format import RESUME_ONLY, is_export
from kippo.checkpoint.models import build_models
from kippo.config import TrainConfig
from kippo.envs import env_module
from kippo.errors import CheckpointError, ConfigError, first_line


def check_env_ids(ckpt: dict, p: str, allow_env_module=()) -> None:
    """Refuse env ids that would import a module the user did not allow by name."""
    allow = {allow_env_module} if isinstance(allow_env_module, str) else set(allow_env_module or ())
    for where, env_id in (("env.id", ckpt["env"]["id"]), ("config.env_id", ckpt["config"].get("env_id"))):
        mod = env_module(env_id)
        if mod is not None and mod not in allow:
            raise CheckpointError(f"{p!r}: its {where} {env_id!r} would import and run the Python module {mod!r}; "
                                  f"refused. If you trust that module, pass --allow-env-module {mod} "
                                  f"(Python: allow_env_module=[{mod!r}])")


# ---- the one completeness check every reader gets ------------------------------------------

_NUM = (int, float)
_LAYOUT = {  # field -> type(s); dict values: their own required fields
    "config": dict, "algo": str, "iteration": int, "global_step": int, "env_state": (dict, type(None)),
    "env": {"id": str, "kwargs": dict, "obs_dim": int, "act_dim": int, "action_low": list, "action_high": list,
            "dt": _NUM},
    "obs_norm": {"mean": torch.Tensor, "var": torch.Tensor, "count": _NUM, "epsilon": _NUM, "clip": _NUM},
    "reward_norm": {"mean": _NUM, "var": _NUM, "count": _NUM, "discounted_return": _NUM, "epsilon": _NUM,
                    "clip": _NUM, "gamma": _NUM},
    "spec": {"policy_input_dim": int, "latent_dim": (int, type(None)), "latent_action_dim": (int, type(None)),
             "hidden_layers": int, "hidden_size": int},
    "model": {"actor_critic": dict, "koopman": (dict, type(None))},
    "optim": {"actor_critic": dict, "koopman": (dict, type(None))},
    "rng": {"torch": torch.Tensor, "numpy": dict},
    "train_state": {"next_obs": torch.Tensor, "next_done": bool, "ewma": (int, float, type(None)), "episodes": int,
                    "elapsed_s": _NUM},
}


def validate(ckpt: dict, p: str) -> None:
    """The layout above, complete and consistent (dimensions, algorithm, weights that fit the
    spec, a valid config), or a CheckpointError naming the first field that is not: so no reader
    meets a KeyError or a shape error later."""
    def bad(field: str, why: str):
        raise CheckpointError(f"{p!r} is not a complete kippo checkpoint: {field} {why}; it was edited or written "
                              "by another tool: use the original file or retrain")

    def check(d: dict, layout: dict, prefix: str) -> None:
        for key, want in layout.items():
            name = prefix + key
            if key not in d:
                bad(name, "is missing")
            if isinstance(want, dict):
                if not isinstance(d[key], dict):
                    bad(name, f"is a {type(d[key]).__name__}, not a dict")
                check(d[key], want, name + ".")
            elif not isinstance(d[key], want) or (want is int and isinstance(d[key], bool)):
                bad(name, f"is a {type(d[key]).__name__}")

    exported = is_export(ckpt)
    layout = dict(_LAYOUT)
    if exported:  # an export (kippo export, the zoo) has no resume-only parts, and says where it came from
        layout = {k: v for k, v in layout.items() if k not in RESUME_ONLY}
        layout["export"] = {"created": str, "source": str, "commit": str}
    check(ckpt, layout, "")
    env, spec, cfgd = ckpt["env"], ckpt["spec"], ckpt["config"]
    algo = ckpt["algo"]
    if algo not in ALGORITHMS or cfgd.get("algo") != algo:
        bad("algo", f"is {algo!r} (config.algo {cfgd.get('algo')!r}); kippo knows {', '.join(ALGORITHMS)}")
    if cfgd.get("env_id") != env["id"]:
        bad("config.env_id", f"({cfgd.get('env_id')!r}) differs from env.id ({env['id']!r})")
    _check_config_types(cfgd, bad)
    try:
        TrainConfig.from_dict({k: v for k, v in cfgd.items() if k != "allow_env_module"}).resolve()
    except (ConfigError, TypeError, ValueError) as e:
        bad("config", f"is invalid ({first_line(e, 150)})")
    d, a = env["obs_dim"], env["act_dim"]
    if d < 1 or a < 1:
        bad("env.obs_dim / act_dim", f"are {d} / {a}")
    shaped = [("obs_norm.mean", ckpt["obs_norm"]["mean"]), ("obs_norm.var", ckpt["obs_norm"]["var"])]
    if not exported:
        shaped.append(("train_state.next_obs", ckpt["train_state"]["next_obs"]))
    for name, t in shaped:
        if tuple(t.shape) != (d,):
            bad(name, f"has shape {tuple(t.shape)}, env.obs_dim is {d}")
    for name in ("action_low", "action_high"):
        if len(env[name]) != a or not all(isinstance(x, _NUM) and math.isfinite(x) for x in env[name]):
            bad("env." + name, f"is not {a} finite numbers (env.act_dim)")
    if any(lo > hi for lo, hi in zip(env["action_low"], env["action_high"])):
        bad("env.action_low", "exceeds env.action_high")
    if not (math.isfinite(env["dt"]) and env["dt"] > 0):
        bad("env.dt", f"is {env['dt']!r}; the time between two agent steps is a positive number of seconds")
    on = ckpt["obs_norm"]
    if not (torch.isfinite(on["mean"]).all() and torch.isfinite(on["var"]).all() and (on["var"] >= 0).all()):
        bad("obs_norm", "holds non-finite means or negative or non-finite variances")
    if not all(math.isfinite(on[k]) and on[k] >= 0 for k in ("count", "epsilon", "clip")):
        bad("obs_norm", "has a negative or non-finite count, epsilon or clip")
    koop = ALGORITHMS[algo].koopman
    if (ckpt["model"]["koopman"] is not None) != koop or (
            not exported and (ckpt["optim"]["koopman"] is not None) != koop):
        bad("model.koopman", f"does not match algo {algo!r}")
    if koop:
        for k in ("latent_dim", "latent_action_dim"):
            if spec[k] != cfgd.get(k):
                bad("spec." + k, f"({spec[k]!r}) differs from config.{k} ({cfgd.get(k)!r})")
    want_in = spec["latent_dim"] if koop else d
    if spec["policy_input_dim"] != want_in:
        bad("spec.policy_input_dim", f"is {spec['policy_input_dim']}, expected {want_in}")
    _check_weights(ckpt, bad, koop)
    try:
        build_models(ckpt)
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as e:
        bad("model", f"does not fit spec/env ({first_line(e, 150)})")
    kw = env["kwargs"]
    if not all(isinstance(k, str) for k in kw):
        bad("env.kwargs", "has non-string keys")
    if not exported:
        _check_resume_state(ckpt, bad)


def _check_resume_state(ckpt: dict, bad) -> None:
    """What only resuming reads (optim, rng, env_state): consistent with the weights."""
    for part in ("actor_critic", "koopman"):
        weights, adam = ckpt["model"][part], ckpt["optim"][part]
        if weights is None:
            continue
        if not isinstance(adam.get("step"), _NUM):
            bad(f"optim.{part}.step", "is missing")
        for key in ("exp_avg", "exp_avg_sq"):
            st = adam.get(key)
            if not isinstance(st, dict) or (st and (set(st) != set(weights) or any(
                    not torch.is_tensor(st[n]) or st[n].shape != weights[n].shape for n in weights))):
                bad(f"optim.{part}.{key}", "does not match the weights")
    gen = ckpt["rng"]["torch"]
    if gen.dtype != torch.uint8 or gen.numel() != torch.Generator().get_state().numel():
        bad("rng.torch", "is not a torch generator state")
    if ckpt["rng"]["numpy"].get("bit_generator") != "PCG64":
        bad("rng.numpy", "is not a numpy PCG64 state")
    es = ckpt["env_state"]
    if es is not None:
        for k in ("elapsed_steps", "np_random", "raw_obs", "ep_return", "ep_length"):
            if k not in es:
                bad("env_state." + k, "is missing")
        if "mujoco_state" not in es and "linear_state" not in es:
            bad("env_state", "has neither mujoco_state nor linear_state")


def _check_config_types(cfgd: dict, bad) -> None:
    """Each saved TrainConfig field has its field's type (a seed that is text would reach numpy's
    seeding; a learning rate that is a list, the optimiser)."""

    hints = typing.get_type_hints(TrainConfig, include_extras=False)
    for f in dataclasses.fields(TrainConfig):
        if f.name not in cfgd or f.name == "allow_env_module":
            continue
        v, tp = cfgd[f.name], hints[f.name]
        args = typing.get_args(tp)
        optional = type(None) in args
        base = next((a for a in args if a is not type(None)), tp) if optional else tp
        if v is None and optional:
            continue
        origin = typing.get_origin(base) or base
        if origin is typing.Literal:
            ok = v in typing.get_args(base)
        elif origin in (list, tuple):
            ok = isinstance(v, (list, tuple)) and all(isinstance(x, int) and not isinstance(x, bool) for x in v) \
                if typing.get_args(base)[:1] == (int,) else isinstance(v, (list, tuple))
        elif origin is bool:
            ok = isinstance(v, bool)
        elif origin is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif origin is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        elif origin is str:
            ok = isinstance(v, str)
        else:
            ok = True
        if not ok:
            bad(f"config.{f.name}", f"is {v!r}, not a {getattr(base, '__name__', base)}")


MAX_PARAMS = 50_000_000  # per network: far above any kippo model; an edited spec cannot make us allocate more


def _check_weights(ckpt: dict, bad, koop: bool) -> None:
    """Every weight the spec's networks have, with their shapes, and no other: named one by one,
    so a missing `actor_logstd` or an edited dimension reads as such."""
    spec, env = ckpt["spec"], ckpt["env"]
    d, a = env["obs_dim"], env["act_dim"]
    sizes = [spec["policy_input_dim"], spec["hidden_size"], d, a] + ([spec["latent_dim"], spec["latent_action_dim"]]
                                                                    if koop else [])
    if min(sizes) < 1 or spec["hidden_layers"] < 0 or spec["hidden_layers"] > 64:
        bad("spec", f"has impossible sizes {spec}")
    width = max(sizes)
    if width * width * (spec["hidden_layers"] + 4) * 3 > MAX_PARAMS:
        bad("spec", f"describes networks far larger than the file holds ({spec})")
    with torch.device("meta"):  # shapes only: nothing is allocated
        nets = {"actor_critic": ActorCritic(1, spec["policy_input_dim"], a)}
        if koop:
            nets["koopman"] = KoopmanModel(1, d, a, spec["latent_dim"], spec["latent_action_dim"],
                                           spec["hidden_layers"], spec["hidden_size"])
    for part, net in nets.items():
        want = {k: tuple(v.shape[1:]) for k, v in net.state_dict().items()}  # without the trial dimension
        got = ckpt["model"][part]
        for k in sorted(set(want) - set(got)):
            bad(f"model.{part}.{k}", "is missing")
        for k in sorted(set(got) - set(want)):
            bad(f"model.{part}.{k}", "is not a weight of this network")
        for k, shape in want.items():
            t = got[k]
            if not torch.is_tensor(t) or not t.is_floating_point():
                bad(f"model.{part}.{k}", f"is a {type(t).__name__}, not a float tensor")
            if tuple(t.shape) != shape:
                bad(f"model.{part}.{k}", f"has shape {tuple(t.shape)}; the spec gives {shape}")
