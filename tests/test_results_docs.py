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


def test_grid_table_keeps_the_thesis_settings_not_run_yet(monkeypatch):
    # a grid landed part-way (here Hopper's with two of its six settings) still lists the thesis' other
    # four rows, marked as not run, so that the table says what is missing
    real = MOD.grid_settings
    monkeypatch.setattr(MOD, "grid_settings", lambda env: {k: v for k, v in real(env).items()
                                                           if k in ((16, 3), (48, 3))} if env == "Hopper-v4" else {})
    monkeypatch.setattr(MOD, "grid_baseline", lambda env: {})
    rows = [r.split(" | ") for r in MOD.grid_table().splitlines() if r.startswith("| Hopper-v4")]
    assert [r[1] for r in rows] == ["16, 3", "32, 3", "48, 3 (selected)", "48, 1", "48, 5", "48, 10"]
    assert [r[1] for r in rows if r[3] == "not run yet"] == ["32, 3", "48, 1", "48, 5", "48, 10"]
    assert rows[-1][5] == "1789.5 ± 132.2"  # the thesis' (48, 10), Table 4.6
    assert rows[0][3] != "not run yet" and rows[0][2] == "1-4"
