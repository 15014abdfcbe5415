"""The README is a first page and the guide holds the rest: every reference in them resolves (the
same check `.ci/run` runs with the API build, docs/guide/make_api.py), the README stays short, and
the API page's first session runs."""

from __future__ import annotations

import importlib.util
import os
import re

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
_spec = importlib.util.spec_from_file_location("make_api", os.path.join(ROOT, "docs", "guide", "make_api.py"))
make_api = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_api)


def test_every_reference_in_the_readme_and_the_guide_resolves():
    assert make_api.broken_references() == []


def test_the_reference_check_sees_a_broken_name_and_a_broken_link(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("`koopman_tools.no_such_function` and `kippo.algo.reference.update`; [x](missing.md)\n")
    bad = make_api.broken_references([str(page)])
    assert len(bad) == 2 and "no_such_function" in bad[0] and "missing.md" in bad[1]


def test_the_readme_is_a_first_page():
    lines = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read().splitlines()
    assert len(lines) <= 150, len(lines)
    quick = next(i for i, line in enumerate(lines) if line.startswith("## Quickstart"))
    assert quick < 25 and "uv run kippo train" in "\n".join(lines[quick:quick + 8])
    for page in ("training", "inspection", "experiments", "agents", "checkpoints", "layout", "api"):
        assert f"docs/guide/{page}.md" in "\n".join(lines), page


def test_the_api_pages_first_session_runs():
    text = open(os.path.join(ROOT, "docs", "guide", "api.md"), encoding="utf-8").read()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    code = code.replace("episodes=10", "episodes=2").replace("range(7)", "range(1)")
    scope: dict = {}
    exec(compile(code, "docs/guide/api.md", "exec"), scope)  # noqa: S102 - our own page's example
    assert set(scope["fitted"]) == {"learned", "dmdc"}
