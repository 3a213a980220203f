"""The front door stays short and every link in it and in docs/ leads somewhere: the README
under 200 lines, each relative link (and #anchor) of README.md and docs/*.md pointing to a file
(and heading) that exists, and every docs page one click from the README."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code, where brackets are not links."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def _links(path: Path) -> list[str]:
    return LINK.findall(_prose(path.read_text()))


def slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it: lower case, punctuation dropped, spaces to '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (GitHub numbers repeated ones -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for line in re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M).splitlines():
        m = re.match(r"#{1,6} (.+)", line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def test_slug_is_githubs():
    assert slug("`pvra-viz train`: train the PVRA network") == "pvra-viz-train-train-the-pvra-network"
    assert slug("Prediction records (`--pred NAME=FILE`, written by methods and `pvra-viz predict`)") == (
        "prediction-records---pred-namefile-written-by-methods-and-pvra-viz-predict")
    assert slug("`python app.py` (or `pvra-viz app`): the viewer") == "python-apppy-or-pvra-viz-app-the-viewer"


def test_readme_is_a_short_front_door():
    lines = README.read_text().splitlines()
    assert len(lines) < 200, f"README.md has {len(lines)} lines: move the detail into docs/"
    assert "make test" in README.read_text()  # CI runs the README's test command


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_to_a_file_and_heading_that_exist(path):
    broken = []
    for target in _links(path):
        if re.match(r"[a-z]+:", target):  # https:, mailto: ...
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            broken.append(f"{target}: no file {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading '#{anchor}' in {dest.relative_to(ROOT)}")
    assert not broken, f"{path.relative_to(ROOT)}: broken links:\n" + "\n".join(broken)


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in _links(README)}
    assert PAGES and not [p.name for p in PAGES if p.resolve() not in linked]


def _code_names(path: Path) -> list[str]:
    """The project's files (``pvra_viz/x/y.py``) and names (``pvra_viz.x.y``) that a page's
    inline code mentions."""
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    spans = re.findall(r"`([^`\n]*)`", text)
    return [m for span in spans for m in re.findall(r"pvra_viz(?:[/.][\w]+(?:\.py)?)*/?", span)]


def _exists(name: str) -> bool:
    if "/" in name or name == "pvra_viz":
        return (ROOT / name).exists()
    parts = name.split(".")
    for i in range(len(parts), 0, -1):  # the longest importable module, then attributes
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_the_modules_and_names_the_docs_mention_exist():
    """Files move (models/train.py went to training/): a page naming a module that is no longer
    there fails here, not in a newcomer's hands."""
    missing = [f"{p.relative_to(ROOT)}: {name}" for p in [README, *PAGES] for name in _code_names(p) if not _exists(name)]
    assert not missing, "docs name modules that do not exist:\n" + "\n".join(missing)


def test_the_link_check_finds_a_broken_link_and_anchor(tmp_path):
    (tmp_path / "a.md").write_text("# Title\n\n[ok](#title) [bad](#nope) [gone](missing.md) `[code](x.md)`\n")
    assert _links(tmp_path / "a.md") == ["#title", "#nope", "missing.md"]
    assert anchors(tmp_path / "a.md") == {"title"}
    (tmp_path / "b.md").write_text("`pvra_viz/models/train.py`, `pvra_viz.metrics.no_such_name` and `pvra_viz/geometry.py`")
    names = _code_names(tmp_path / "b.md")
    assert names == ["pvra_viz/models/train.py", "pvra_viz.metrics.no_such_name", "pvra_viz/geometry.py"]
    assert [_exists(n) for n in names] == [False, False, True]
