"""Search spaces: the thesis' Table 4.8, custom spaces from JSON / YAML, their validation, a
deterministic sampler and trial ids.

A space maps TrainConfig field names (or the aliases w1 w2 w3 / layers / neurons) to
    [v1, v2, ...]                        a choice among values
    {"low": a, "high": b, "step": s}     a choice among a, a+s, ..., b
    {"low": a, "high": b}                uniform in [a, b]  ("log": true: log-uniform)
    v                                    a fixed value
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import typing

import numpy as np
import yaml

from kippo.config import TRACKING, TrainConfig
from kippo.terms import TERMS
from kippo.errors import first_line
from kippo.experiments.runner import CONTROLLED, ExperimentError

# Table 4.8
THESIS_SPACE: dict = {
    "latent_dim": [16, 32, 48, 64],
    "horizon": [1, 3, 5, 10],
    "hidden_layers": [1, 2, 3],
    "hidden_size": [64, 128, 192, 256],
    **{t.weight: dict(zip(("low", "high", "step"), t.sweep)) for t in TERMS},  # the loss weights (kippo.terms)
}
ALIASES = {**{t.symbol: t.weight for t in TERMS}, "layers": "hidden_layers",
           "neurons": "hidden_size", "latent": "latent_dim", "latent_dimension": "latent_dim"}
# TrainConfig fields that are not hyperparameters of a trial
NOT_TUNABLE = CONTROLLED | {"device", "track_tensorboard", "checkpoint_every", "torch_threads", *TRACKING}


def known_names() -> list[str]:
    return sorted(f.name for f in dataclasses.fields(TrainConfig) if f.name not in NOT_TUNABLE)


def _types() -> dict:
    return typing.get_type_hints(TrainConfig)


def _base_type(tp):
    """int / float / bool / str for a field's annotation (Optional[...] and Literal unwrapped)."""
    origin = typing.get_origin(tp)
    if origin is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _base_type(args[0])
    if origin is typing.Literal:
        return type(typing.get_args(tp)[0])
    return tp


MAX_CHOICES = 100_000  # values one hyperparameter may take (a step of 1e-12 would fill the memory)


def coerce(name: str, value):
    tp = _base_type(_types()[name])
    if tp is bool:
        if not isinstance(value, bool):
            raise ExperimentError(f"search space: {name} takes true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise ExperimentError(f"search space: {name} takes integers, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ExperimentError(f"search space: {name} takes numbers, got {value!r}")
        if not math.isfinite(float(value)):
            raise ExperimentError(f"search space: {name} takes finite numbers, got {value!r}")
        return round(float(value), 10)
    return value


def normalise(space: dict) -> dict:
    """Validate a space and write it in one form: {name: {"choice": [...]}} or
    {name: {"uniform": [low, high], "log": bool}}. Unknown names raise ExperimentError (listing the
    known ones) before any work starts."""
    if not isinstance(space, dict) or not space:
        raise ExperimentError("search space: expected a non-empty mapping of hyperparameter -> values; write "
                              "{name: [values] | {low, high, step} | value}, e.g. w_rec: [0.25, 0.5]")
    known = known_names()
    out = {}
    unknown = []
    for raw_name, spec in space.items():
        name = ALIASES.get(raw_name, raw_name)
        if name not in known:
            unknown.append(raw_name)
            continue
        if name in out:
            raise ExperimentError(f"search space: {name} is given twice ({raw_name!r} is an alias)")
        out[name] = _normalise_one(name, spec)
    if unknown:
        raise ExperimentError(f"search space: unknown hyperparameter(s) {unknown}; known: {', '.join(known)} "
                              f"(aliases: {', '.join(f'{a}={b}' for a, b in ALIASES.items())})")
    return dict(sorted(out.items()))


def _normalise_one(name: str, spec) -> dict:
    if isinstance(spec, list):
        if not spec:
            raise ExperimentError(f"search space: {name}: empty list of values")
        return {"choice": [coerce(name, v) for v in spec]}
    if isinstance(spec, dict):
        extra = set(spec) - {"low", "high", "step", "log"}
        if extra or not {"low", "high"} <= set(spec):
            raise ExperimentError(f"search space: {name}: expected a list, a value, or "
                                  f'{{"low", "high"[, "step" | "log"]}}; got {spec!r}')
        try:
            low, high = float(spec["low"]), float(spec["high"])
            step = float(spec["step"]) if "step" in spec else None
        except (TypeError, ValueError):
            raise ExperimentError(f"search space: {name}: low, high and step must be numbers; got {spec!r}") from None
        if not all(math.isfinite(v) for v in (low, high, 1.0 if step is None else step)):
            raise ExperimentError(f"search space: {name}: low, high and step must be finite; got {spec!r}")
        if not high >= low:
            raise ExperimentError(f"search space: {name}: high {high} < low {low}")
        if step is not None:
            if step <= 0:
                raise ExperimentError(f"search space: {name}: step must be > 0")
            n = int(math.floor((high - low) / step + 1e-9)) + 1
            if n > MAX_CHOICES:
                raise ExperimentError(f"search space: {name}: {n} values from low, high and step; at most "
                                      f"{MAX_CHOICES} (use a larger step, or omit it for a uniform range)")
            return {"choice": [coerce(name, round(low + i * step, 10)) for i in range(n)]}
        if _base_type(_types()[name]) is int:
            if high - low + 1 > MAX_CHOICES:
                raise ExperimentError(f"search space: {name}: {int(high - low + 1)} integers from low to high; at "
                                      f"most {MAX_CHOICES}")
            return {"choice": [coerce(name, v) for v in range(int(low), int(high) + 1)]}
        log = bool(spec.get("log", False))
        if log and low <= 0:
            raise ExperimentError(f"search space: {name}: log-uniform needs low > 0")
        return {"uniform": [low, high], "log": log}
    return {"choice": [coerce(name, spec)]}


def load_space(path: str | None) -> dict:
    """The Table 4.8 space, or the one in a JSON / YAML file; normalised and validated."""
    if path is None:
        return normalise(THESIS_SPACE)
    if not os.path.exists(path):
        raise ExperimentError(f"--space {path!r}: no such file")
    with open(path) as f:
        text = f.read()
    try:
        if path.endswith((".yaml", ".yml")):
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # json.JSONDecodeError, yaml.YAMLError
        raise ExperimentError(f"--space {path!r}: cannot parse it as {'YAML' if path.endswith(('.yaml', '.yml')) else 'JSON'} "
                              f"({first_line(e, 150)}); write {{name: [values] | {{low, high, step}} | value}}") from None
    return normalise(data)


def _draw(spec: dict, rng: np.random.Generator):
    if "choice" in spec:
        v = spec["choice"][int(rng.integers(len(spec["choice"])))]
        return v.item() if hasattr(v, "item") else v
    low, high = spec["uniform"]
    if spec.get("log"):
        return round(float(math.exp(rng.uniform(math.log(low), math.log(high)))), 10)
    return round(float(rng.uniform(low, high)), 10)


def sample(space: dict, n: int, seed: int) -> list[dict]:
    """n distinct configurations (fewer when the space has fewer), deterministic in seed: the
    first k of sample(space, n, seed) are sample(space, k, seed) for any k <= n."""
    rng = np.random.default_rng(seed)
    seen: set[str] = set()
    out: list[dict] = []
    tries = 0
    while len(out) < n and tries < 100 * n + 1000:
        tries += 1
        p = {name: _draw(spec, rng) for name, spec in space.items()}
        key = json.dumps(p, sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def trial_id(algo: str, params: dict) -> str:
    """A trial's id: a hash of its method and hyperparameters."""
    blob = json.dumps({"algo": algo, **params}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]
