"""Untrusted text inside markdown: a string from a file or a browser, shown as exactly that text.

viser 1.1.1 renders ``gui.add_markdown`` with react-markdown, GFM and raw HTML, *without
sanitising* (its own comment: "script tags included"): a ``<iframe srcdoc=...>`` in a
samples.csv cell runs script in the app's origin, ``![x](http://...)`` loads an image, a bare
``www.site`` becomes a link, a ``|`` splits a table cell. So every string this code did not write
itself (sample ids, method names and specs, failure reasons, tags, notes, kit and part names,
paths, checkpoint fields, error messages that quote any of them) goes through one of these before
it is put into markdown:

- :func:`md_text`: running text or a table cell. Every ASCII punctuation character becomes a
  numeric character reference (``<`` -> ``&#60;``), which markdown decodes to a plain character
  of a text node; with no literal punctuation left, no markdown or HTML construct can start
  (tags, links, images, autolinks, emphasis, table pipes, code spans). Line breaks and control
  characters become spaces (a table row stays one row).
- :func:`md_code`: the same text in monospace (raw ``<code>`` around :func:`md_text`: inside a
  backtick code span references are not decoded, and a backtick in the text would end it).
- :func:`md_block`: a multi-line message (a traceback) as a fenced code block whose fence is
  longer than any run of backticks in it.

Long strings are cut to ``max_chars`` with the number of characters left out said (a line of
10,000 characters must not push a panel's table off the screen). report.md uses the same
functions; report.html escapes with ``html.escape`` (it writes HTML, not markdown).
"""

from __future__ import annotations

import re
import string
import unicodedata

MAX_CHARS = 300
MAX_BLOCK_CHARS = 4000
MAX_MESSAGE_CHARS = 1000  # an error message quoting a file: longer than a name, still bounded
_PUNCTUATION = frozenset(string.punctuation)
_BACKTICKS = re.compile(r"`+")


def _clip(value: object, max_chars: int) -> str:
    text = str(value)
    if len(text) > max_chars:
        return f"{text[:max_chars]}… ({len(text) - max_chars:,} more characters)"
    return text


def _char(c: str) -> str:
    if c in _PUNCTUATION:
        return f"&#{ord(c)};"
    if c.isspace() or unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp"):
        return " "
    return c


def md_text(value: object, max_chars: int = MAX_CHARS) -> str:
    """``value`` as markdown that renders as exactly its text (one line, at most ``max_chars``)."""
    return "".join(_char(c) for c in _clip(value, max_chars))


def md_code(value: object, max_chars: int = MAX_CHARS) -> str:
    """``value`` in monospace, as markdown that renders as exactly its text."""
    return f"<code>{md_text(value, max_chars)}</code>"


def md_block(value: object, max_chars: int = MAX_BLOCK_CHARS) -> str:
    """A multi-line ``value`` as a fenced code block (its lines kept, nothing in it interpreted)."""
    text = "".join(c if c == "\n" or not (unicodedata.category(c) in ("Cc", "Cf") or c in "\u2028\u2029") else " "
                   for c in _clip(value, max_chars).replace("\r\n", "\n"))
    longest = max((len(m.group()) for m in _BACKTICKS.finditer(text)), default=0)
    fence = "`" * max(3, longest + 1)
    return f"{fence}\n{text}\n{fence}"
