"""The experiment subcommands of `kippo` (kippo/cli.py dispatches to COMMANDS). Each parses a
dataclass config with tyro and calls a function a notebook can call too (compare.compare,
ablate.ablate, grid.grid, sweep.sweep, analysis.analyze)."""

from __future__ import annotations

import sys

from kippo.experiments import ablate, analysis, compare, grid, sweep
from kippo.experiments.jobs import JobsFailed


def _interruptible(main):
    """The command's main, with Ctrl-C and failed jobs reported in one line each (exit 130 / 1)."""
    def run(argv: list[str]) -> int:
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
    return run


COMMANDS = {"compare": _interruptible(compare.main), "ablate": _interruptible(ablate.main),
            "grid": _interruptible(grid.main),
            "sweep": _interruptible(sweep.main), "analyze": analysis.main}
