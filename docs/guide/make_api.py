"""Build the API pages of koopman_tools (the notebooks' and `kippo inspect`'s Python API) from its
docstrings with pdoc, into docs/api/ (not in git: build it here, `.ci/run` builds it on every run):

    uv run python docs/guide/make_api.py [OUT_DIR]      # then open OUT_DIR/index.html

Fails (exit 1, naming them) on a reference that does not resolve: a `koopman_tools.X` or `kippo.X`
name in backticks in README.md or docs/guide/*.md that is not an importable module or attribute,
or a relative link there to a file that does not exist; and on any warning pdoc gives.
"""

from __future__ import annotations

import glob
import importlib
import os
import re
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
MODULES = ("koopman_tools", "koopman_tools.mpc", "koopman_tools.closed_loop", "koopman_tools.robustness",
           "koopman_tools.predictors", "koopman_tools.control")
PAGES = [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(HERE, "*.md")))
NAME = re.compile(r"`((?:koopman_tools|kippo)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def resolves(dotted: str) -> bool:
    """A module, or an attribute of one (its longest importable prefix)."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for p in parts[i:]:
            if not hasattr(obj, p):
                return False
            obj = getattr(obj, p)
        return True
    return False


def broken_references(pages=PAGES) -> list[str]:
    bad = []
    for page in pages:
        text = open(page, encoding="utf-8").read()
        rel = os.path.relpath(page, ROOT)
        for name in sorted(set(NAME.findall(text))):
            if not resolves(name.rstrip(".")):
                bad.append(f"{rel}: `{name}` does not resolve")
        for target in LINK.findall(text):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            path = os.path.normpath(os.path.join(os.path.dirname(page), target.split("#")[0]))
            if not os.path.exists(path):
                bad.append(f"{rel}: link {target} -> {os.path.relpath(path, ROOT)} does not exist")
    return bad


def main(argv: list[str]) -> int:
    os.environ.setdefault("PDOC_ALLOW_EXEC", "1")  # gymnasium's MuJoCo import probes glfw in a subprocess
    out = argv[0] if argv else os.path.join(ROOT, "docs", "api")
    bad = broken_references()
    import pdoc
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc(*MODULES, output_directory=__import__("pathlib").Path(out))
    bad += [f"pdoc: {w.message}" for w in caught if "pdoc" in (w.filename or "")]
    if bad:
        print("broken references:\n" + "\n".join(bad), file=sys.stderr)
        return 1
    print(f"wrote {out}/index.html ({', '.join(MODULES)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
