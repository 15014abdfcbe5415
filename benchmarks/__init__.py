"""kippo's benchmarks, in one place (not tests: numbers, measured side by side in one run on one
machine, written into docs/benchmarks.md, one section each, between its markers):

    kippo bench                      training throughput (steps/s), the representation's floor, issue targets
    python -m benchmarks training    the same command
    python -m benchmarks policy      the exported ONNX policy's actions per second
    python -m benchmarks experiments `kippo compare` with --jobs 1 against --jobs N
    python -m benchmarks inspect     `kippo inspect`'s stages, as fresh processes
    python -m benchmarks viewer      `kippo view` start-up to the first frame in a browser
    python -m benchmarks mpc         one Koopman MPC step (koopman_tools.mpc) per shipped agent

Each module has a dataclass config read by tyro (`--help` lists its options) and a `main(argv)`;
`report` holds what they share (the machine's line, the sections of docs/benchmarks.md). This
package sits above kippo, koopman_tools and viz: it imports them, none of them imports it
(`kippo bench` reaches it through the `kippo.commands` entry point, as `kippo inspect` reaches
koopman_tools)."""

BENCHMARKS = {  # name -> module: `python -m benchmarks NAME`
    "training": "benchmarks.training",
    "policy": "benchmarks.policy",
    "experiments": "benchmarks.experiments",
    "inspect": "benchmarks.inspect_stages",
    "viewer": "benchmarks.viewer",
    "mpc": "benchmarks.mpc",
}
