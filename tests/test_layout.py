"""The house plan, checked: no import cycle among kippo, koopman_tools and viz; no first-party
import hidden inside a function (where cycles hide); every other import inside a function says
why on its line (only optional or heavy third-party modules are imported late); and each layer of
kippo imports only the layers below it (docs/guide/layout.md, "Where things are").

Reads the source with `ast` (nothing is imported), so it sees every import, also those a test
run never reaches."""

from __future__ import annotations

import ast
import functools
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("kippo", "koopman_tools", "viz", "benchmarks")

# kippo's layers, bottom first, one folder each (the two top-level modules of the first layer and
# the commands on top are files): a module may import its own layer and those below, never above
KIPPO_LAYERS = [
    ("kippo.errors", "kippo.algorithms", "kippo.terms"),  # the error types; the tables of algorithms and loss terms
    ("kippo.config",),  # TrainConfig: the CLI's options and the per-env defaults
    ("kippo.envs",),  # CleanRL's wrappers, per-trial normalisation, the linear test system
    ("kippo.algo",),  # the algorithm: networks, losses, kernels, optimiser, inference, rollout, state, metrics
    ("kippo.run",),  # the run's plumbing: files, locks, logs, progress, the process supervisor
    ("kippo.zoo",),  # the shipped agents' lookup (zoo:ENV/ALGO names) and their files
    ("kippo.checkpoint",),  # the format, its paths, io, validation, snapshot/restore, models
    ("kippo.training",),  # train(): the loop, its minibatch steps, resume, the spare core, the workers
    ("kippo.agent",),  # a trained agent: eval, the policy (load_policy, predict), ONNX export, zoo publishing
    ("kippo.experiments",),  # compare, ablate, grid, sweep, analyze; their jobs and backends (local, Ray)
    ("kippo.cli",),  # the command line (each command imported when it runs)
]
# a folder is one layer: no module of a folder sits in another layer than its folder
FOLDERS = sorted(n.split(".")[1] for names in KIPPO_LAYERS for n in names if (ROOT / n.replace(".", "/")).is_dir())


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


MODULES = _modules()


def _imports(path: pathlib.Path):
    """(line, target modules, inside a function?, the source line) for every import statement."""
    tree = ast.parse(path.read_text(), str(path))
    lines = path.read_text().splitlines()

    def walk(node, in_fn: bool):
        for ch in ast.iter_child_nodes(node):
            fn = in_fn or isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(ch, ast.Import):
                yield ch.lineno, [a.name for a in ch.names], in_fn, lines[ch.lineno - 1]
            elif isinstance(ch, ast.ImportFrom) and ch.level == 0 and ch.module:
                # `from pkg import name`: the submodule pkg.name where there is one, else pkg
                yield ch.lineno, [f"{ch.module}.{a.name}" if f"{ch.module}.{a.name}" in MODULES else ch.module
                                  for a in ch.names], in_fn, lines[ch.lineno - 1]
            yield from walk(ch, fn)

    yield from walk(tree, False)


def _first_party(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


@functools.cache
def _edges() -> dict[str, set[str]]:
    """module -> the first-party modules its imports run: the target and the packages above it
    (importing a.b.c runs a/__init__ and a/b/__init__ first), except the importer's own packages,
    which are already running."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        own = {".".join(mod.split(".")[:i]) for i in range(1, mod.count(".") + 1)}
        for _, targets, _, _ in _imports(path):
            for t in targets:
                if not _first_party(t):
                    continue
                parts = t.split(".")
                for i in range(1, len(parts) + 1):
                    m = ".".join(parts[:i])
                    if m in MODULES and m not in own and m != mod:
                        graph[mod].add(m)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_the_packages_and_their_imports():
    """The test below could pass by reading nothing: it reads every module, and knows real edges."""
    assert {"kippo.training.loop", "kippo.checkpoint.io", "koopman_tools.loading", "viz.app"} <= set(MODULES)
    g = _edges()
    assert "kippo.algo.state" in g["kippo.training.loop"]
    assert "kippo.checkpoint" in g["koopman_tools.loading"]


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    cycles = _cycles(_edges())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


# the modules that import first-party code late, each line with its reason (the cycle test above
# still sees these imports): `kippo view`'s entry answers --help and argument errors before torch
# and viser load, and times those imports as the "imports" stage it prints; the package `kippo`
# resolves its API (kippo.train, kippo.load_policy) on first use (PEP 562), so that importing any
# kippo module does not import the trainer; `kippo`'s command line imports each command's modules
# when that command runs, so that `kippo --help` imports neither torch nor onnx
LATE_FIRST_PARTY = {"viz.cli", "kippo", "kippo.cli"}


def test_no_first_party_import_inside_a_function():
    """An import inside a function is where a cycle hides: first-party imports live at the top."""
    hidden = [f"{path.relative_to(ROOT)}:{line}: {src.strip()}"
              for mod, path in MODULES.items() for line, targets, in_fn, src in _imports(path)
              if in_fn and any(_first_party(t) for t in targets) and not (mod in LATE_FIRST_PARTY and "#" in src)]
    assert not hidden, "first-party imports inside functions:\n" + "\n".join(hidden)


def test_every_late_import_says_why():
    """A third-party import inside a function (an optional or heavy dependency: Ray, pykoopman,
    plotly, matplotlib, ...) carries a comment on its line that says why it is late."""
    silent = [f"{path.relative_to(ROOT)}:{line}: {src.strip()}"
              for mod, path in MODULES.items() for line, targets, in_fn, src in _imports(path)
              if in_fn and "#" not in src]
    assert not silent, "imports inside functions without a reason on their line:\n" + "\n".join(silent)


def _layer(mod: str) -> int | None:
    best = None
    for i, names in enumerate(KIPPO_LAYERS):
        for n in names:
            if (mod == n or mod.startswith(n + ".")) and (best is None or len(n) > best[1]):
                best = (i, len(n))
    return None if best is None else best[0]


@pytest.mark.parametrize("mod", [m for m in MODULES if m.startswith("kippo.")])
def test_kippo_layers_import_only_downward(mod):
    assert _layer(mod) is not None, f"{mod} is in no layer of KIPPO_LAYERS: place it (and say so in docs/guide/layout.md)"
    up = sorted(t for t in _edges()[mod] if t.startswith("kippo.") and _layer(t) > _layer(mod))
    assert not up, f"{mod} (layer {_layer(mod)}) imports layers above it: {up}"


def test_each_folder_is_one_layer():
    """A layer is a folder of kippo (or a top-level module): no module of a folder is placed in
    another layer than its folder's, and every folder is placed."""
    inside = [n for names in KIPPO_LAYERS for n in names
              if n.count(".") != 1 or not ((ROOT / "kippo" / n.split(".")[1]).is_dir()
                                           or (ROOT / "kippo" / n.split(".")[1]).with_suffix(".py").exists())]
    assert not inside, f"layers that name a module inside a folder, or nothing: {inside}"
    folders = sorted(p.name for p in (ROOT / "kippo").iterdir() if p.is_dir() and (p / "__init__.py").exists())
    assert sorted(FOLDERS) == folders, f"folders without a layer: {sorted(set(folders) - set(FOLDERS))}"


def test_kippo_never_imports_koopman_tools_or_viz_and_koopman_tools_never_viz():
    g = _edges()
    bad = [(m, t) for m in g for t in g[m]
           if (m.startswith("kippo") and not t.startswith("kippo")) or (m.startswith("koopman_tools") and t.startswith("viz"))
           or (t.startswith("benchmarks") and not m.startswith("benchmarks"))]
    assert not bad, f"imports against the flow benchmarks -> viz -> koopman_tools -> kippo: {bad}"


def test_kippo_help_imports_neither_torch_nor_onnx():
    """`kippo --help` answers from the command table alone (kippo/cli.py imports each command's
    modules when it runs). A subprocess, so that this test run's own imports do not count."""
    import subprocess
    import sys
    code = ("import sys\nfrom kippo.cli import main\nassert main(['--help']) == 0\n"
            "print(sorted(m for m in ('torch', 'onnx', 'gymnasium', 'kippo.experiments', 'kippo.training') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "usage: kippo <command>" in out.stdout and out.stdout.strip().endswith("[]"), out.stdout
