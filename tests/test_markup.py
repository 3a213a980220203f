"""pvra_viz.markup: untrusted text in markdown renders as exactly that text, and nothing else.

The browser half (no element made, no script run, in every view) is
tests/browser/test_hostile_text_browser.py; this file renders the helpers' output with a
CommonMark + GFM-tables parser that passes raw HTML through (markdown-it, the grammar
react-markdown parses in viser) and checks that only text comes out, the very text given."""

from __future__ import annotations

import html
import re

import pytest

from pvra_viz.markup import MAX_CHARS, WORD_JOINER, md_block, md_code, md_text

# The strings of issue 27: each would make an element, a link, a load or a broken table if
# interpolated as it is.
HOSTILE = [
    '<iframe srcdoc="<script>parent.document.title=&quot;XSS&quot;</script>"></iframe>',
    '<img src=x onerror="window.__pvra_xss=1">',
    "[click](javascript:alert(1))",
    "![pixel](http://127.0.0.1:1/track.png)",
    "<http://example.com/auto>",
    "www.example.com and http://example.com/x and someone@example.com",
    "a | b | c",
    "`code` ``two`` *em* _em_ **strong** ~~del~~ \\*not\\* x_y_z",
    "# heading",
    "- item",
    "12. item",
    "> quote",
    "    four spaces",
    "line one\nline two\r\n- a list\n> quote",
    "&amp; &#60;script&#62; &lt;b&gt;",
    "x" * 10_000,
]
PLAIN = ["icp-gt", "refine-pvra", "stage_2/0", "sun_gear", "/tmp/evals/demo-2026", "T/A 1.5 mm, e_step 0.101 (pass)"]


def _markdown_it():
    markdown_it = pytest.importorskip("markdown_it")  # markdown-it-py: a test dependency
    md = (markdown_it.MarkdownIt("commonmark", {"html": True, "linkify": True})
          .enable("table").enable("strikethrough").enable("linkify"))
    md.linkify.set({"fuzzy_link": False, "fuzzy_email": True})  # as GFM: links www., scheme:// and addresses
    return md


def _text_of(rendered: str) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", rendered)).replace(WORD_JOINER, "")


@pytest.mark.parametrize("value", HOSTILE + PLAIN)
def test_md_text_renders_as_exactly_the_text_in_a_paragraph_and_in_a_table_cell(value):
    md = _markdown_it()
    expected = " ".join(value.replace("\r", " ").split(" ")).replace("\n", " ")[:MAX_CHARS]
    rendered = md.render(md_text(value))
    assert re.findall(r"<(\w+)", rendered) == ["p"], rendered  # one paragraph, no other element
    assert _text_of(rendered).strip().startswith(expected.strip()), rendered
    table = md.render(f"| a | b |\n|---|---|\n| {md_text(value)} | {md_code(value)} |")
    assert table.count("<td>") == 2 and table.count("<tr>") == 2, table  # no pipe or newline split the row
    tags = set(re.findall(r"<(\w+)", table)) - {"table", "thead", "tbody", "tr", "th", "td", "code"}
    assert not tags, table


@pytest.mark.parametrize("value", PLAIN)
def test_plain_names_stay_readable_in_a_markdown_file(value):
    assert md_text(value) == value  # report.md read in a terminal: no entities for ordinary names


def test_a_long_string_is_cut_and_says_how_much_was_left_out():
    out = md_text("x" * 10_000)
    assert out.startswith("x" * MAX_CHARS) and out.endswith("(9,700 more characters)")


def test_md_code_is_a_code_span_unless_a_backtick_or_pipe_would_break_out():
    assert md_code("a_b <c>") == "`a_b <c>`"
    assert md_code("a`b | c") == "<code>a\\`b \\| c</code>"


def test_md_block_keeps_lines_and_fences_past_any_backtick_run():
    out = md_block("Traceback:\n  ```\n  ````x\nend <b>")
    fence = out.splitlines()[0]
    assert fence == "`````" and out.endswith("\n`````")
    assert out.splitlines()[1:-1] == ["Traceback:", "  ```", "  ````x", "end <b>"]
    rendered = _markdown_it().render(out)
    assert re.findall(r"<(\w+)", rendered) == ["pre", "code"] and "&lt;b&gt;" in rendered


def test_our_own_markdown_keeps_addresses_from_becoming_links():
    from pvra_viz.markup import md_document

    doc = md_document("| Step Acc@0.15d (headline) | 0.9 |\n\nmail someone@example.com")
    assert "@" in doc and all(doc[i - 1] == WORD_JOINER for i, c in enumerate(doc) if c == "@")
    assert md_document(doc) == doc and md_document(md_text("a@b.com")) == md_text("a@b.com")  # idempotent
    rendered = _markdown_it().render(doc)
    assert "<a " not in rendered and "Step Acc" in rendered
