"""Untrusted text inside markdown: a string from a file or a browser, shown as exactly that text.

viser 1.1.1 renders ``gui.add_markdown`` with react-markdown, GFM and raw HTML, *without
sanitising* (its own comment: "script tags included"): a ``<iframe srcdoc=...>`` in a
samples.csv cell runs script in the app's origin, ``![x](http://...)`` loads an image, a bare
``www.site`` becomes a link, a ``|`` splits a table cell. So every string this code did not write
itself (sample ids, method names and specs, failure reasons, tags, notes, kit and part names,
paths, checkpoint fields, error messages that quote any of them) goes through one of these before
it is put into markdown:

- :func:`md_text`: running text or a table cell. ``<``, ``>`` and ``&`` become ``&lt;``, ``&gt;``,
  ``&amp;`` (no tag, no entity); the characters that open a markdown construct inside a line
  (`` ` * ~ [ ] | \\ ``, ``_`` unless inside a word) get a backslash, and so do the starts of a
  block (``#``, ``>``, ``-``, ``1.`` first in a line); an invisible word joiner breaks the
  patterns GFM links with no syntax at all (``://``, ``www.``, ``@``). What is left can only be text, and report.md stays readable as a file
  (``icp-gt``, ``stage_2/0`` unchanged). Line breaks and control characters become spaces (a
  table row stays one row).
- :func:`md_code`: the same text in monospace (a backtick code span, whose content markdown never
  parses, or raw ``<code>`` around :func:`md_text` when a backtick or ``|`` in the text would end
  the span or split a table cell).
- :func:`md_block`: a multi-line message (a traceback) as a fenced code block whose fence is
  longer than any run of backticks in it.

Long strings are cut to ``max_chars`` with the number of characters left out said (a line of
10,000 characters must not push a panel's table off the screen). report.md uses the same
functions; report.html escapes with ``html.escape`` (it writes HTML, not markdown).
"""

from __future__ import annotations

import re
import unicodedata

MAX_CHARS = 300
MAX_BLOCK_CHARS = 4000
MAX_MESSAGE_CHARS = 1000  # an error message quoting a file: longer than a name, still bounded
_HTML = {"<": "&lt;", ">": "&gt;", "&": "&amp;"}
WORD_JOINER = "\u2060"
_BACKSLASHED = frozenset("\\`*~[]|")
_BLOCK_START = re.compile(r"^(\s*)(?=[#>+=-]|\d+[.)])")
_BACKTICKS = re.compile(r"`+")


def _clip(value: object, max_chars: int) -> str:
    text = str(value)
    if len(text) > max_chars:
        return f"{text[:max_chars]}… ({len(text) - max_chars:,} more characters)"
    return text


def _is_control(c: str) -> bool:
    return unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")


def md_text(value: object, max_chars: int = MAX_CHARS) -> str:
    """``value`` as markdown that renders as exactly its text (one line, at most ``max_chars``)."""
    text = "".join(" " if c.isspace() or _is_control(c) else c for c in _clip(value, max_chars))
    out = []
    for i, c in enumerate(text):
        if c in _HTML:
            out.append(_HTML[c])
        elif c in _BACKSLASHED:
            out.append("\\" + c)
        elif c == "_" and not (0 < i < len(text) - 1 and text[i - 1].isalnum() and text[i + 1].isalnum()):
            out.append("\\_")  # inside a word (stage_2) an underscore cannot start emphasis
        elif (c == ":" and text.startswith("//", i + 1)) or (c == "." and text[max(0, i - 3):i].lower() == "www") \
                or c == "@":
            # GFM links bare URLs and addresses in the decoded text (remark's autolink literal is a
            # find-and-replace over text nodes), so no escape stops it: an invisible word joiner
            # before the mark breaks the pattern, and the text reads the same.
            out.append(WORD_JOINER + c)
        else:
            out.append(c)
    escaped = "".join(out)
    match = _BLOCK_START.match(escaped)
    if match:  # a heading, quote, list item or rule if this text starts a line: its first mark escaped
        head = match.end()
        digits = re.match(r"\d+", escaped[head:])
        at = head + (digits.end() if digits else 0)
        escaped = escaped[:at] + "\\" + escaped[at:]
    if escaped.startswith(" "):
        escaped = "&#32;" + escaped[1:]  # four leading spaces would make a code block
    return escaped


def md_code(value: object, max_chars: int = MAX_CHARS) -> str:
    """``value`` in monospace, as markdown that renders as exactly its text: a backtick code span
    (its content is never parsed: no tag, link or emphasis) when the text holds no backtick to end
    it and no ``|`` to split a table cell; else raw ``<code>`` around :func:`md_text`."""
    text = "".join(" " if c.isspace() or _is_control(c) else c for c in _clip(value, max_chars))
    if "`" not in text and "|" not in text and text.strip():
        return f"`{text}`"
    return f"<code>{md_text(text, max_chars=len(text))}</code>"


def md_block(value: object, max_chars: int = MAX_BLOCK_CHARS) -> str:
    """A multi-line ``value`` as a fenced code block (its lines kept, nothing in it interpreted)."""
    text = "".join(c if c == "\n" or not _is_control(c) else " " for c in _clip(value, max_chars).replace("\r\n", "\n"))
    longest = max((len(m.group()) for m in _BACKTICKS.finditer(text)), default=0)
    fence = "`" * max(3, longest + 1)
    return f"{fence}\n{text}\n{fence}"


_BARE_AT = re.compile("(?<!\u2060)@")


def md_document(markdown: str) -> str:
    """A whole markdown text of ours with every ``@`` behind a word joiner: GFM links anything shaped
    like an address, and ``Step Acc@0.15d`` is one (``Acc`` at ``0.15d``); ``@`` means nothing
    else in markdown, so this changes no other construct (idempotent with :func:`md_text`)."""
    return _BARE_AT.sub(WORD_JOINER + "@", markdown)
