"""`kippo export RUN --onnx FILE`: a checkpoint's deterministic policy as one ONNX graph, to run
where kippo is not installed (onnxruntime alone, any language it has bindings for).

The graph is what kippo.agent.policy.FrozenPolicy computes, node for node:

    obs [N, d] float32
      -> (x - mean) / sqrt(var + eps), clipped to [-clip, clip]   the frozen statistics (in float64 when
                                                                  they were kept in float64, as in training)
      -> state encoder phi_x (KIPPO; tanh MLP, last layer linear)
      -> actor mean (tanh MLP, last layer linear)
      -> clipped to [action_low, action_high]
    action [N, A] float32

Nothing of the decoder, the action encoder, K, B or the critic: at deployment only the state
encoder is needed (thesis, Section 5.2). The graph is built from the checkpoint's tensors with
onnx.helper (Gemm + Tanh), not traced from torch, so it holds exactly these nodes. The model's
metadata (`custom_metadata_map` in onnxruntime) says what it is for: env id, spaces, algo, kippo's
version and commit (see METADATA_KEYS).
"""

from __future__ import annotations

import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from kippo import checkpoint as ckpt_mod
from kippo.checkpoint.format import git_commit, now
from kippo.envs import NORM_EPS, OBS_CLIP
from kippo.errors import ConfigError
from kippo.run.atomic import atomic_open

OPSET = 17
IR_VERSION = 8  # onnxruntime >= 1.10 reads it
METADATA_KEYS = ("format", "env_id", "env_kwargs", "algo", "observation_space", "action_space", "obs_norm",
                 "kippo_version", "kippo_commit", "checkpoint_commit", "source", "created", "global_step")


def _mlp(nodes: list, inits: list, x: str, weights: dict, prefix: str, name: str) -> str:
    """Append Gemm (+ Tanh between layers) nodes for the tanh MLP `prefix.layers.i.{weight,bias}`
    (torch.nn shapes: weight [out, in]); returns the output's name."""
    n = sum(1 for k in weights if k.startswith(f"{prefix}.layers.") and k.endswith(".weight"))
    for i in range(n):
        w = weights[f"{prefix}.layers.{i}.weight"].numpy().astype(np.float32)  # [out, in]
        b = weights[f"{prefix}.layers.{i}.bias"].numpy().astype(np.float32)  # [out]
        inits += [numpy_helper.from_array(w, f"{name}.{i}.weight"), numpy_helper.from_array(b, f"{name}.{i}.bias")]
        y = f"{name}.{i}.out"
        nodes.append(helper.make_node("Gemm", [x, f"{name}.{i}.weight", f"{name}.{i}.bias"], [y], transB=1,
                                      name=f"{name}.{i}"))  # x [N, in] @ W^T [in, out] + b -> [N, out]
        if i < n - 1:
            nodes.append(helper.make_node("Tanh", [y], [f"{y}.tanh"], name=f"{name}.{i}.tanh"))
            y = f"{y}.tanh"
        x = y
    return x


def _normalize(nodes: list, inits: list, obs_norm: dict) -> str:
    """obs -> the clipped, normalised observation in float32, in the statistics' dtype as
    kippo.envs.normalize_obs computes it."""
    mean = obs_norm["mean"].numpy()
    wide = mean.dtype == np.float64
    dt, onnx_dt = (np.float64, TensorProto.DOUBLE) if wide else (np.float32, TensorProto.FLOAT)
    scale = np.sqrt(obs_norm["var"].numpy().astype(dt) + NORM_EPS).astype(dt)
    inits += [numpy_helper.from_array(mean.astype(dt), "obs_mean"), numpy_helper.from_array(scale, "obs_scale"),
              numpy_helper.from_array(np.array(-OBS_CLIP, np.float32), "obs_clip_low"),
              numpy_helper.from_array(np.array(OBS_CLIP, np.float32), "obs_clip_high")]
    x = "obs"
    if wide:
        nodes.append(helper.make_node("Cast", ["obs"], ["obs_wide"], to=onnx_dt, name="obs_to_float64"))
        x = "obs_wide"
    nodes += [helper.make_node("Sub", [x, "obs_mean"], ["obs_centred"], name="obs_centre"),
              helper.make_node("Div", ["obs_centred", "obs_scale"], ["obs_scaled"], name="obs_scale")]
    x = "obs_scaled"
    if wide:
        nodes.append(helper.make_node("Cast", [x], ["obs_scaled_f32"], to=TensorProto.FLOAT, name="obs_to_float32"))
        x = "obs_scaled_f32"
    nodes.append(helper.make_node("Clip", [x, "obs_clip_low", "obs_clip_high"], ["obs_normalised"], name="obs_clip"))
    return "obs_normalised"


def metadata(ckpt: dict, source: str = "") -> dict[str, str]:
    """The model's metadata (strings; structured values as JSON)."""
    env, on = ckpt["env"], ckpt["obs_norm"]
    d, a = int(env["obs_dim"]), int(env["act_dim"])
    exp = ckpt.get("export") or {}
    return {
        "format": "kippo-onnx-policy 1",
        "env_id": env["id"],
        "env_kwargs": json.dumps(env.get("kwargs") or {}),
        "algo": ckpt["algo"],
        "observation_space": json.dumps({"shape": [d], "dtype": "float32", "raw": True}),
        "action_space": json.dumps({"shape": [a], "dtype": "float32", "low": [float(v) for v in env["action_low"]],
                                    "high": [float(v) for v in env["action_high"]]}),
        "obs_norm": json.dumps({"epsilon": NORM_EPS, "clip": OBS_CLIP, "count": float(on["count"])}),
        "kippo_version": ckpt.get("versions", {}).get("kippo", ""),
        "kippo_commit": git_commit(),  # the code that wrote this file
        "checkpoint_commit": exp.get("commit", ""),  # the code that exported the checkpoint (zoo agents), if any
        "source": source,
        "created": now(),
        "global_step": str(int(ckpt.get("global_step", 0))),
    }


def to_onnx(ckpt: dict, source: str = "") -> onnx.ModelProto:
    """The checkpoint's deterministic policy as a checked ONNX model (see the module's docstring)."""
    env, model = ckpt["env"], ckpt["model"]
    nodes: list = []
    inits: list = []
    x = _normalize(nodes, inits, ckpt["obs_norm"])
    if model.get("koopman") is not None:
        x = _mlp(nodes, inits, x, model["koopman"], "encoder", "state_encoder")  # [N, latent]
    x = _mlp(nodes, inits, x, model["actor_critic"], "actor_mean", "actor")  # [N, A]
    inits += [numpy_helper.from_array(np.asarray(env["action_low"], np.float32), "action_low"),
              numpy_helper.from_array(np.asarray(env["action_high"], np.float32), "action_high")]
    # Clip takes scalar bounds only: the per-dimension box is Max then Min (broadcast over N)
    nodes += [helper.make_node("Max", [x, "action_low"], ["action_above_low"], name="action_low_clip"),
              helper.make_node("Min", ["action_above_low", "action_high"], ["action"], name="action_high_clip")]
    d, a = int(env["obs_dim"]), int(env["act_dim"])
    graph = helper.make_graph(
        nodes, f"kippo_{ckpt['algo']}_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", d])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", a])], initializer=inits)
    m = helper.make_model(graph, producer_name="kippo", opset_imports=[helper.make_opsetid("", OPSET)],
                          doc_string=f"{env['id']} {ckpt['algo']} policy: raw observation [N, {d}] -> action [N, {a}] "
                                     "(frozen normalisation, state encoder, actor mean, action box)")
    m.ir_version = IR_VERSION
    helper.set_model_props(m, metadata(ckpt, source))
    onnx.checker.check_model(m, full_check=True)
    return m


def export_onnx(run: str, out: str, allow_env_module: tuple[str, ...] = ()) -> onnx.ModelProto:
    """Write the policy of `run` (checkpoint, run directory, export or zoo: name) to `out`."""
    if os.path.isdir(out):
        raise ConfigError(f"--onnx {out!r} is a directory; give a file name, e.g. {os.path.join(out, 'policy.onnx')}")
    path = ckpt_mod.resolve_path(run)
    m = to_onnx(ckpt_mod.load(path, allow_env_module=allow_env_module), source=os.path.abspath(path))
    with atomic_open(out, "wb") as f:  # never a half-written model under the name
        f.write(m.SerializeToString())
    return m
