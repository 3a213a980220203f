"""pvra_viz.markup: untrusted text in markdown renders as exactly that text, and nothing else.

The browser half (no element made, no script run, in every view) is
tests/browser/test_hostile_text_browser.py; this file checks the strings themselves, and that
a CommonMark + GFM parser (markdown-it, as react-markdown parses the same grammar) makes only text
of them."""

from __future__ import annotations

import html

import pytest

from pvra_viz.markup import MAX_CHARS, md_block, md_code, md_text

# The strings of issue 27: each would make an element, a link, a load or a broken table if
# interpolated as it is.
HOSTILE = [
    '<iframe srcdoc="<script>parent.document.title=&quot;XSS&quot;</script>"></iframe>',
    '<img src=x onerror="window.__pvra_xss=1">',
    "[click](javascript:alert(1))",
    "![pixel](http://127.0.0.1:1/track.png)",
    "www.example.com and http://example.com/x and someone@example.com",
    "a | b | c",
    "`code` ``two`` *em* _em_ **strong** ~~del~~ # heading",
    "line one\nline two\r\n- a list\n> quote",
    "{alert(1)} &amp; &#60;script&#62;",
    "x" * 10_000,
]


@pytest.mark.parametrize("value", HOSTILE)
def test_md_text_leaves_no_markdown_or_html_syntax_and_reads_back_as_the_text(value):
    out = md_text(value, max_chars=len(value))
    assert not any(c in out for c in "<>[]()!`*_~|{}\n\r:@") or set(value) <= {"x"}
    expected = value.replace("\n", " ").replace("\r", " ")
    assert html.unescape(out) == expected


def test_a_long_string_is_cut_and_says_how_much_was_left_out():
    out = html.unescape(md_text("x" * 10_000))
    assert out.startswith("x" * MAX_CHARS) and "9,700 more characters" in out


def test_md_code_is_monospace_around_the_escaped_text():
    out = md_code("a_b <c>")
    assert out == "<code>a&#95;b &#60;c&#62;</code>"


def test_md_block_keeps_lines_and_fences_past_any_backtick_run():
    out = md_block("Traceback:\n  ```\n  ````x\nend")
    fence = out.splitlines()[0]
    assert fence == "`````" and out.endswith("\n`````")
    assert out.splitlines()[1:-1] == ["Traceback:", "  ```", "  ````x", "end"]


def _markdown_it():
    markdown_it = pytest.importorskip("markdown_it")  # markdown-it-py: a test dependency
    return markdown_it.MarkdownIt("commonmark", {"html": True}).enable("table").enable("strikethrough")


@pytest.mark.parametrize("value", HOSTILE)
def test_a_gfm_parser_with_raw_html_makes_only_text_of_it(value):
    md = _markdown_it()
    for source in (f"before {md_text(value)} after", f"| a | b |\n|---|---|\n| {md_text(value)} | {md_code(value)} |"):
        rendered = md.render(source)
        tags = {t for t in ("<iframe", "<img", "<a ", "<script", "<em", "<strong", "<del", "<h1", "<li", "<blockquote")
                if t in rendered}
        assert not tags, (value, rendered)
        if "|" in source.splitlines()[0]:
            assert rendered.count("<td>") == 2, rendered  # one row, two cells: no pipe split a cell
