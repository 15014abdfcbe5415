"""The experiment subcommands of `kippo` (kippo/cli.py dispatches to COMMANDS). Each parses a
dataclass config with tyro and calls a function a notebook can call too (compare.compare,
ablate.ablate, grid.grid, sweep.sweep, analysis.analyze)."""

from __future__ import annotations

import sys

from kippo.executors.jobs import JobsFailed


def _compare(argv: list[str]) -> int:
    from kippo.experiments.compare import main
    return _interruptible(main, argv)


def _ablate(argv: list[str]) -> int:
    from kippo.experiments.ablate import main
    return _interruptible(main, argv)


def _grid(argv: list[str]) -> int:
    from kippo.experiments.grid import main
    return _interruptible(main, argv)


def _sweep(argv: list[str]) -> int:
    from kippo.experiments.sweep import main
    return _interruptible(main, argv)


def _analyze(argv: list[str]) -> int:
    from kippo.experiments.analysis import main
    return main(argv)


def _interruptible(main, argv: list[str]) -> int:
    try:
        return main(argv)
    except KeyboardInterrupt:
        print("interrupted: the finished runs and the checkpoints are kept; run the same command again to "
              "continue", file=sys.stderr)
        return 130
    except JobsFailed as e:  # --jobs N: each failed job's traceback, then the one summary
        for trace in e.traces:
            if trace:
                print(trace, file=sys.stderr)
        print(f"kippo: error: {e}", file=sys.stderr)
        return 1


COMMANDS = {"compare": _compare, "ablate": _ablate, "grid": _grid, "sweep": _sweep, "analyze": _analyze}
