"""The generated sections of docs/results/README.md and README.md (the six-row summary, the
statistics, the EWMA readings, the subsets, the grids, the selection effect, the switches) are what
docs/results/make_summary.py writes from the committed per-seed CSVs: a landed run whose
make_summary.py was not rerun, or a hand edit between the markers, fails here."""

import importlib.util
import os

import pytest

from kippo.bench import read_section, write_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load():
    spec = importlib.util.spec_from_file_location("make_summary", os.path.join(ROOT, "docs", "results",
                                                                             "make_summary.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MOD = _load()


@pytest.mark.parametrize("key", list(MOD.SECTIONS), ids=lambda k: f"{os.path.relpath(k[0], ROOT)}:{k[1]}")
def test_generated_section_is_current(key):
    path, name = key
    assert read_section(path, name) == MOD.SECTIONS[key]().strip(), (
        f"{os.path.relpath(path, ROOT)}'s section {name!r} is not what make_summary.py writes from the "
        "committed CSVs now: run `uv run python docs/results/make_summary.py` and commit the result")


def test_read_section_mirrors_write_section(tmp_path):
    # what the check above reads is what make_summary wrote; the text around a section is kept
    p = str(tmp_path / "README.md")
    with open(p, "w", encoding="utf-8") as f:
        f.write("# title\n\nbefore\n")
    assert read_section(p, "stats") is None
    write_section(p, "stats", "\n| a | b |\n|---|---|\n")
    write_section(p, "other", "x")
    assert read_section(p, "stats") == "| a | b |\n|---|---|"
    write_section(p, "stats", "| c |")
    assert read_section(p, "stats") == "| c |" and read_section(p, "other") == "x"
    assert open(p, encoding="utf-8").read().startswith("# title\n\nbefore\n")
