"""The generated sections of docs/results/README.md and README.md (the six-row summary, the
statistics, the EWMA readings, the subsets, the grids, the selection effect, the switches) are what
docs/results/make_summary.py writes from the committed per-seed CSVs: a landed run whose
make_summary.py was not rerun, or a hand edit between the markers, fails here."""

import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load():
    spec = importlib.util.spec_from_file_location("make_summary", os.path.join(ROOT, "docs", "results",
                                                                             "make_summary.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MOD = _load()


def section(path: str, name: str) -> str:
    with open(path, encoding="utf-8") as f:
        text = f.read()
    begin, end = f"<!-- {name}: begin -->", f"<!-- {name}: end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, f"{path}: markers of section {name!r}"
    return text[text.index(begin) + len(begin):text.index(end)].strip()


@pytest.mark.parametrize("key", list(MOD.SECTIONS), ids=lambda k: f"{os.path.relpath(k[0], ROOT)}:{k[1]}")
def test_generated_section_is_current(key):
    path, name = key
    assert section(path, name) == MOD.SECTIONS[key]().strip(), (
        f"{os.path.relpath(path, ROOT)}'s section {name!r} is not what make_summary.py writes from the "
        "committed CSVs now: run `uv run python docs/results/make_summary.py` and commit the result")


def test_a_stale_section_is_caught(tmp_path):
    # the check above can fail: the same extraction on a copy with one number changed differs
    path = MOD.RESULTS_README
    with open(path, encoding="utf-8") as f:
        text = f.read()
    body = section(path, "stats")
    changed = text.replace(body, body.replace("12", "13", 1))
    p = tmp_path / "README.md"
    p.write_text(changed, encoding="utf-8")
    assert section(str(p), "stats") != MOD.stats_table().strip()
