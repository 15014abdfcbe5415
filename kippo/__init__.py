"""kippo: PPO and Koopman-Inspired PPO, with the tools to audit the learned latent dynamics.

The Python API, two lines from a trained agent (docs/guide/agents.md, "Using an agent outside kippo"):

    results = kippo.train(env_id="Hopper-v4", algo="kippo", total_timesteps=100_000)  # one TrialResult per seed
    policy = kippo.load_policy(results[0].run_dir)  # or "zoo:Hopper-v4"; policy.predict(obs) -> (action, None)

Everything else lives in the subpackages (docs/guide/layout.md, "Where things are"). The names above resolve on
first use (PEP 562), so that `import kippo.errors` and the commands' --help stay light.
"""

__all__ = ["FrozenPolicy", "TrainConfig", "load_policy", "train"]


def __getattr__(name: str):
    if name == "train":
        from kippo.training import train  # lazy (PEP 562): importing the package must not import the trainer
        return train
    if name in ("load_policy", "FrozenPolicy"):
        from kippo.agent import policy  # lazy (PEP 562): importing the package must not import torch
        return getattr(policy, name)
    if name == "TrainConfig":
        from kippo.config import TrainConfig  # lazy (PEP 562): as above
        return TrainConfig
    raise AttributeError(f"module 'kippo' has no attribute {name!r}")
