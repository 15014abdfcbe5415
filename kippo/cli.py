"""`kippo` command line: `kippo train`, `kippo eval`, ... Each subcommand parses a dataclass
config with tyro and calls a function a notebook could call too."""

from __future__ import annotations

import errno
import os
import shlex
import sys
import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Optional

import tyro
from rich.console import Console
from rich.table import Table

from kippo.errors import CheckpointError, ConfigError, DivergenceError, EnvError

# `kippo --help` and `kippo <command> --help` answer without torch, onnx or the experiments: each
# command imports what it runs when it runs (python -X importtime -m kippo.cli --help shows it)

USAGE = """usage: kippo <command> [options]

commands:
  train     train PPO / RPO / KIPPO (one seed, or several batched with --seeds)
  eval      evaluate a checkpoint with its frozen observation statistics
  export    a run's checkpoint without its resume-only state (--out), or its policy as ONNX (--onnx)
  zoo       list the trained agents that ship with kippo (zoo:ENV[/ALGO] names them)
  inspect   audit a checkpoint's latent dynamics (report.html, summary.json)
  view      watch rollouts and latent dynamics in the browser (viser)
  bench     measure steps per second (writes docs/benchmarks.md)
  compare   PPO vs KIPPO (vs RPO) over seeds: table and training curves
  ablate    KIPPO's loss subsets (thesis Table 4.7)
  grid      latent dimension x horizon grid (Tables 4.5/4.6)
  sweep     hyperparameter sweep on Ray Tune (Table 4.8)
  analyze   hyperparameter importance, box and contour plots of a sweep

`kippo <command> --help` lists a command's options."""


def _train(argv: list[str]) -> int:
    from kippo.config import TrainConfig  # lazy: the command runs it (kippo --help stays light)
    from kippo.training import train  # lazy: the command runs it (kippo --help stays light)
    cfg = tyro.cli(TrainConfig, args=argv, prog="kippo train")
    results = train(cfg)
    _print_summary(results)
    return 130 if any(r.interrupted for r in results) else 0


def _print_summary(results) -> None:
    """The table, then the full checkpoint paths (never cut to the terminal's width) and the
    commands a user runs next on them."""
    table = Table(title="kippo train: summary")
    for col in ("seed", "steps", "episodes", "final EWMA", "CTE", "SPS", "wall s"):
        table.add_column(col)
    for r in results:
        table.add_row(str(r.seed), str(r.global_step), str(r.episodes),
                      "-" if r.final_ewma is None else f"{r.final_ewma:.2f}",
                      "-" if r.cte is None else f"{r.cte:.4f}", f"{r.sps:.0f}", f"{r.wall_s:.0f}")
    console = Console()
    console.print(table)
    dirs = [os.path.abspath(r.run_dir) for r in results]
    print("checkpoints:")
    for r in results:
        print(f"  seed {r.seed}: {os.path.abspath(r.checkpoint)}")
    if any(r.interrupted for r in results):
        print("interrupted: checkpoints saved at the last completed iteration; continue with:\n"
              f"  kippo train --resume {' '.join(shlex.quote(d) for d in dirs)}")
    first = shlex.quote(dirs[0])
    print("next:\n"
          f"  kippo eval {first} --episodes 10\n"
          f"  kippo inspect {first}\n"
          f"  kippo view {first}")


def _eval(argv: list[str]) -> int:
    from kippo.agent.evaluate import EvalConfig, evaluate  # lazy: the command runs it (kippo --help stays light)
    cfg = tyro.cli(EvalConfig, args=argv, prog="kippo eval")
    rets = evaluate(cfg.checkpoint, cfg.episodes, cfg.seed, cfg.stochastic, cfg.device,
                    allow_env_module=cfg.allow_env_module)
    mode = "stochastic" if cfg.stochastic else "deterministic"
    print(f"{cfg.checkpoint}: {len(rets)} episodes ({mode}), return mean {rets.mean():.2f} std {rets.std():.2f}")
    return 0


@dataclass
class ExportConfig:
    """Export a run's agent: `--out FILE.pt`, the checkpoint without its optimiser and RNG state
    (eval, inspect, view and koopman_tools.load read it; it cannot be resumed), and/or `--onnx
    FILE.onnx`, the deterministic policy as one ONNX graph (frozen normalisation, state encoder,
    actor mean, action box) for onnxruntime, without kippo."""

    run: tyro.conf.Positional[str]
    """run directory, checkpoint file, export or zoo:ENV[/ALGO] name"""
    out: Optional[str] = None
    """the export's path (.pt)"""
    onnx: Optional[str] = None
    """the ONNX policy's path (.onnx)"""
    allow_env_module: tuple[str, ...] = ()
    """Python modules the checkpoint's env id may import (`mod:Env-v0` imports `mod`, i.e. runs
    its code; refused unless named here)"""


def _export(argv: list[str]) -> int:
    cfg = tyro.cli(ExportConfig, args=argv, prog="kippo export")
    from kippo.agent.onnx_export import export_onnx  # lazy: the command runs it (kippo --help stays light)
    from kippo.agent import publish  # lazy: the command runs it (kippo --help stays light)
    if cfg.out is None and cfg.onnx is None:
        raise ConfigError("nothing to write: give --out FILE.pt (a checkpoint export) and/or --onnx FILE.onnx "
                          "(the policy as an ONNX graph)")
    for flag, path, example in (("--out", cfg.out, "agent.pt"), ("--onnx", cfg.onnx, "policy.onnx")):
        if path is not None and os.path.isdir(path):
            raise ConfigError(f"{flag} {path!r} is a directory; give a file name, e.g. {os.path.join(path, example)}")
    if cfg.out is not None:
        publish.export_run(cfg.run, cfg.out, allow_env_module=cfg.allow_env_module)
        print(f"wrote {os.path.abspath(cfg.out)} ({os.path.getsize(cfg.out) / 1024:.0f} kB)")
    if cfg.onnx is not None:
        m = export_onnx(cfg.run, cfg.onnx, allow_env_module=cfg.allow_env_module)
        meta = {p.key: p.value for p in m.metadata_props}
        print(f"wrote {os.path.abspath(cfg.onnx)} ({os.path.getsize(cfg.onnx) / 1024:.0f} kB): {meta['env_id']} "
              f"{meta['algo']} policy, obs [N, {m.graph.input[0].type.tensor_type.shape.dim[1].dim_value}] -> action "
              f"[N, {m.graph.output[0].type.tensor_type.shape.dim[1].dim_value}] (onnxruntime: input 'obs', output "
              "'action')")
    return 0


@dataclass
class ZooConfig:
    """List the trained agents that ship with kippo (`kippo view zoo:Hopper-v4`,
    `koopman_tools.load("zoo:Hopper-v4/ppo")`)."""

    add: tuple[str, ...] = ()
    """(maintainers) export these run directories into the zoo, evaluate them, update the index"""
    episodes: int = 10
    """evaluation episodes per added agent (frozen statistics, deterministic)"""
    reevaluate: bool = False
    """(maintainers) rerun `kippo eval` on every shipped agent and rewrite the index's eval columns"""


def _zoo(argv: list[str]) -> int:
    cfg = tyro.cli(ZooConfig, args=argv, prog="kippo zoo")
    from kippo import zoo  # lazy: the command runs it (kippo --help stays light)
    from kippo.agent import publish  # lazy: the command runs it (kippo --help stays light)
    if cfg.episodes < 1:
        raise ConfigError(f"--episodes {cfg.episodes}: evaluate at least 1 episode")
    if cfg.add:
        publish.add(list(cfg.add), episodes=cfg.episodes)
    if cfg.reevaluate:
        publish.reevaluate()
    agents = zoo.index()
    seeds = lambda ev: f"{ev['seed']}-{ev['seed'] + ev['episodes'] - 1}"  # episode i: env seed + i
    shared = {(a["eval"]["episodes"], seeds(a["eval"])) for a in agents}
    said = (f"{next(iter(shared))[0]} deterministic episodes, env seeds {next(iter(shared))[1]}" if len(shared) == 1
            else "deterministic episodes, env seeds as shown")
    table = Table(title=f"kippo zoo: shipped agents (EWMA: end of training; eval: `kippo eval NAME`, {said}, "
                  "frozen statistics)")
    table.add_column("name", no_wrap=True)  # what the user types next: never cut
    cols = ("steps", "EWMA", "eval return") + (("eval seeds",) if len(shared) > 1 else ()) + ("kB",)
    for col in cols:
        table.add_column(col, justify="right", no_wrap=True, min_width=len(col) + 1)
    for a in agents:
        ev = a["eval"]
        table.add_row(f"zoo:{a['env']}/{a['algo']}", f"{a['steps']:,}",
                      "-" if a["final_ewma"] is None else f"{a['final_ewma']:.1f}",
                      f"{ev['mean']:.1f} ± {ev['std']:.1f}", *((seeds(ev),) if len(shared) > 1 else ()),
                      f"{a['bytes'] / 1024:.0f}")
    Console().print(table)
    print(f"files: {zoo.HERE}")
    if not zoo.index():
        print("no agents ship with this checkout")
    return 0


def _experiment(name: str):
    """`kippo compare` etc.: kippo.experiments.cli's command, imported when it is run."""
    def run(argv: list[str]) -> int:
        from kippo.experiments.cli import COMMANDS  # lazy: the command runs it (kippo --help stays light)
        return COMMANDS[name](argv)
    return run


EXPERIMENTS = ("compare", "ablate", "grid", "sweep", "analyze")  # kippo.experiments.cli.COMMANDS' names


# Warnings a user of the command line cannot act on (the library API leaves warnings alone):
# (category, module regex, message regex)
THIRD_PARTY_NOISE = (
    (DeprecationWarning, "", ""),  # pkg_resources via pykoopman, gymnasium's "v4 is out of date", swig, ...
    (UserWarning, r"(pkg_resources|lightning|torch|pydmd|pykoopman|gymnasium|pygame)(\.|$)", ""),
    (FutureWarning, r"(sklearn|pykoopman|pydmd|torch)(\.|$)", ""),
)


def quiet_third_party_warnings() -> None:
    """Filter THIRD_PARTY_NOISE, keeping kippo's own warnings. Also for child processes (workers,
    Ray), through PYTHONWARNINGS (category-level only: that syntax takes no module regex)."""
    for category, module, message in THIRD_PARTY_NOISE:
        warnings.filterwarnings("ignore", message=message, category=category, module=module)
    warnings.filterwarnings("default", module=r"kippo|koopman_tools|viz")
    os.environ.setdefault("PYTHONWARNINGS", "ignore::DeprecationWarning")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    import gymnasium  # noqa: F401 - its import puts a DeprecationWarning filter first: import it before ours
    quiet_third_party_warnings()
    cmd, rest = argv[0], argv[1:]
    handlers = {"train": _train, "eval": _eval, "export": _export, "zoo": _zoo}
    handlers.update({name: _experiment(name) for name in EXPERIMENTS})
    for ep in entry_points(group="kippo.commands"):  # inspect (koopman_tools), view (viz), bench (benchmarks)
        handlers.setdefault(ep.name, ep)
    if cmd not in handlers:
        print(f"kippo: unknown command {cmd!r}\n\n{USAGE}", file=sys.stderr)
        return 2

    handler = handlers[cmd]
    if hasattr(handler, "load"):  # an entry point: import its package only when it is asked for
        handler = handler.load()
    try:
        return handler(rest) or 0
    except (ConfigError, EnvError, CheckpointError, DivergenceError) as e:
        print(f"kippo {cmd}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"kippo {cmd}: error: no space left on the device ({e.filename or 'writing a file'}); the last "
              "checkpoint is kept: free some space, then run the command again (kippo train: --resume)",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
