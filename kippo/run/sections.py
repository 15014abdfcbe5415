"""Generated sections of a markdown file: the text between `<!-- name: begin -->` and
`<!-- name: end -->`, replaced by the script that owns it and nothing else (each benchmark owns
one section of docs/benchmarks.md; docs/results/make_summary.py the READMEs' generated tables),
so hand-written prose around them survives a rerun."""

from __future__ import annotations

import os
from typing import Optional

from kippo.run.atomic import write_text


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}: begin -->", f"<!-- {name}: end -->"


def read_section(path: str, name: str) -> Optional[str]:
    """The body of section `name` of a markdown file as write_section wrote it (stripped), None
    if the file lacks its markers: tests/test_results_docs.py compares the READMEs' sections with
    what docs/results/make_summary.py would write now."""
    begin, end = _markers(name)
    with open(path, encoding="utf-8") as f:
        text = f.read()
    if begin not in text or end not in text:
        return None
    return text[text.index(begin) + len(begin):text.index(end)].strip()


def write_section(path: str, name: str, body: str) -> None:
    """Replace the section `name` of a markdown file (between its `<!-- name: begin/end -->`
    markers), keeping the rest: each bench owns one section of docs/benchmarks.md, and
    docs/results/make_summary.py the summary table of the READMEs."""
    begin, end = _markers(name)
    section = f"{begin}\n{body.strip()}\n{end}"
    text = "# Benchmarks\n"
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            text = f.read()
    if begin in text and end in text:
        text = text[:text.index(begin)] + section + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    write_text(path, text)
