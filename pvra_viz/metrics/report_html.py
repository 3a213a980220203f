"""report.html: one evaluation as one file to share, readable offline.

Self-contained: no script, no stylesheet or font to fetch, every image inline (PNG as base64
``data:`` URLs). It holds Table 2 with the 95 % intervals (all steps and per step), the accuracy
curves (curves.png), the ``e_step`` histograms of the methods overlaid, the what-if table, the
paired comparisons, and the worst samples of each method as tiles of the qualitative figure
(``pvra-viz figure``'s drawing: ground truth dashed, the method's boxes solid, the paper's caption).

The tiles need the samples and the methods, which a result read back from disk no longer has:
:func:`worst_tiles` renders them right after scoring (``pvra-viz evaluate`` and the viewer's
evaluation do), and a report written without them says so instead of showing them.
"""

from __future__ import annotations

import base64
import html
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from pvra_viz.metrics.tables import comparisons, table_legend, table_rows

N_WORST = 8
TILE_WIDTH = 320
HIST_BINS = np.linspace(0.0, 0.5, 26)  # e_step bins of 0.02 d; larger errors go to the last bin


@dataclass(frozen=True)
class ReportTile:
    """One rendered sample of one method (a PNG), with its caption."""

    sample_id: str
    png: bytes
    caption: str
    passed: bool | None


def _rank_key(s) -> tuple[float, str]:
    return (-(math.inf if s.e_step is None else s.e_step), s.sample_id)


def worst_scores(result, method: str, n: int = N_WORST) -> list:
    """The ``n`` worst readable scores of a method: missing poses first, then the largest e_step."""
    return sorted((s for s in result.scores_of(method) if s.readable), key=_rank_key)[:n]


def worst_tiles(result, dataset, methods: Sequence, n: int = N_WORST, tile_width: int = TILE_WIDTH) -> dict[str, list[ReportTile]]:
    """The worst ``n`` samples of each method rendered as the qualitative figure's tiles.

    ``methods``: what evaluate scored: objects with ``name`` and ``prediction(sample)``, or
    ``--pred`` spec strings (resolved here against the dataset, and closed again). A sample or
    method that fails to render is left out (the report says how many tiles it has), never
    raised: the report is written anyway."""
    out: dict[str, list[ReportTile]] = {}
    for method in methods:
        if isinstance(method, str):
            try:
                from pvra_viz.predictors.methods import resolve_methods

                (resolved,) = resolve_methods([method], dataset)
            except Exception:  # noqa: BLE001  (it was scored, so this is unexpected: no tiles for it)
                continue
            try:
                out[resolved.name] = _method_tiles(result, dataset, resolved, n, tile_width)
            finally:
                resolved.close()
        else:
            out[method.name] = _method_tiles(result, dataset, method, n, tile_width)
    return out


def _method_tiles(result, dataset, method, n: int, tile_width: int) -> list[ReportTile]:
    import cv2

    from pvra_viz.figures import caption, predict, sample_image

    tiles = []
    for score in worst_scores(result, method.name, n):
        try:
            sample = dataset.sample(*dataset.locate(score.sample_id))
            image = sample_image(sample, predict(method, sample), tile_width)
            ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            if not ok:
                continue
        except Exception:  # noqa: BLE001  (a sample that cannot be drawn: no tile, the report goes on)
            continue
        text, passed = caption(score)
        tiles.append(ReportTile(score.sample_id, data.tobytes(), text, passed))
    return tiles


def _img(png: bytes, alt: str, cls: str = "") -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def histogram_png(result) -> bytes:
    """e_step histograms of every method overlaid (evaluated samples; >= 0.5 d in the last bin)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD

    fig = Figure(figsize=(7, 3.4), dpi=100)
    ax = fig.subplots()
    for m in result.method_names:
        e = np.array([s.e_step for s in result.scores_of(m) if s.readable and s.e_step is not None], dtype=float)
        if e.size:
            ax.hist(np.minimum(e, HIST_BINS[-1] - 1e-9), bins=HIST_BINS, alpha=0.45, label=f"{m} (n = {e.size})")
    ax.axvline(HEADLINE_THRESHOLD, color="0.4", linestyle="--", linewidth=0.8)
    ax.set_xlabel("e_step (fraction of the target's diameter; the last bin holds >= 0.48)")
    ax.set_ylabel("samples")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], cls: str) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _table2(summaries: dict, cls: str) -> str:
    return _table(["metric", *summaries], [[label, *cells] for label, cells in table_rows(summaries)], cls)


def _whatif_html(table: dict) -> str:
    from pvra_viz.metrics.whatif import ACC_KEY, VARIANTS, variant_label

    def f(x) -> str:
        return "-" if x is None else f"{x:.3f}"

    parts = []
    for title, by_method in [("All steps", table["overall"])] + [(f"Step {t}", v) for t, v in table["per_step"].items()]:
        names = list(by_method)
        rows = [[variant_label(v)] + [f"{f(by_method[m][v][ACC_KEY])} / {f(by_method[m][v]['sla_auc'])}" for m in names]
                for v in VARIANTS]
        parts.append(f"<h3>{html.escape(title)}</h3>" + _table(["estimate", *(f"{m}: Acc@0.15d / SLA-AUC" for m in names)],
                                                                rows, "whatif"))
    return "".join(parts)


def _comparisons_html(pairs: list[dict]) -> str:
    from pvra_viz.metrics.intervals import comparison_markdown

    if not pairs:
        return "<p>One method: nothing to compare.</p>"
    lines = comparison_markdown(pairs)
    # The markdown's cells as the text they render to (md_text's escapes undone), escaped once for HTML.
    rows = [[_rendered(c.strip()) for c in _cells(line)] for line in lines[2:] if line.startswith("|")]
    items = "".join(f"<li>{html.escape(_rendered(line[2:]))}</li>" for line in lines if line.startswith("- "))
    return _table([_rendered(c.strip()) for c in _cells(lines[0])], rows, "comparisons") + (f"<ul>{items}</ul>" if items else "")


def _cells(line: str) -> list[str]:
    """A markdown table row's cells (a backslashed ``|`` is inside a cell, not between two)."""
    return [c.replace("\x00", "\\|") for c in line.replace("\\|", "\x00").strip("|").split("|")]


def _rendered(markdown: str) -> str:
    """What a markdown snippet written by :mod:`pvra_viz.markup` renders as, as plain text: its
    code spans, backslash escapes, entities and word joiners undone."""
    import re

    from pvra_viz.markup import WORD_JOINER

    out = []
    for k, piece in enumerate(re.split(r"((?<!\\)`[^`]*`)", re.sub(r"</?code>", "", markdown))):
        if k % 2:  # a code span: its text is literal
            out.append(piece[1:-1])
        else:
            out.append(html.unescape(re.sub(r"\\([!-/:-@\[-`{-~])", r"\1", piece)))
    return "".join(out).replace(WORD_JOINER, "")


def _tiles_html(result, tiles: dict[str, list[ReportTile]] | None) -> str:
    if tiles is None:
        return ("<p>The worst samples' images are not in this report: it was written from a saved evaluation, "
                "without the dataset and the methods to draw them (<code>pvra-viz figure</code> draws them).</p>")
    parts = []
    for m in result.method_names:
        row = tiles.get(m, [])
        cells = "".join(
            f'<figure class="tile">{_img(t.png, f"{m} on {t.sample_id}", "tile-image")}'
            f'<figcaption class="{"pass" if t.passed else "fail" if t.passed is False else ""}">'
            f"<b>{html.escape(t.sample_id)}</b><br>{html.escape(t.caption)}</figcaption></figure>" for t in row)
        parts.append(f'<h3>{html.escape(m)}: the {len(row)} worst samples</h3><div class="tiles">{cells}</div>')
    return "".join(parts)


STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
th { background: #f2f2f2; }
.tiles { display: flex; flex-wrap: wrap; gap: 8px; }
.tile { margin: 0; width: 320px; }
.tile img { width: 320px; display: block; }
figcaption { font-size: 0.8em; }
.pass { color: #007800; } .fail { color: #be0000; }
.legend { font-size: 0.85em; color: #555; max-width: 70em; }
"""


def report_html(result, overall: dict, per_step: dict, curves_png: bytes, tiles: dict[str, list[ReportTile]] | None = None) -> str:
    """The page's text (see the module docstring)."""
    from pvra_viz.metrics.whatif import whatif_table

    title = f"Evaluation: {Path(result.dataset).name}"
    methods = "".join(f"<li><b>{html.escape(m.name)}</b>: <code>{html.escape(str(m.spec or m.source))}</code> ({html.escape(m.kind)})</li>"
                      for m in result.methods)
    per_step_html = "".join(f"<h3>Step {t}</h3>" + _table2(s, f"table2 step-{t}") for t, s in per_step.items())
    body = [
        f"<h1>{html.escape(title)}</h1>",
        f"<p>Dataset <code>{html.escape(result.dataset)}</code> ({html.escape(result.layout)}), kit "
        f"<code>{html.escape(result.kit)}</code>; {result.n_done} of {result.n_samples} samples scored"
        + (" (stopped early)" if result.stopped else "") + f" in {result.elapsed_s:.1f} s.</p>",
        f"<ul>{methods}</ul>",
        "<h2>Table 2: all steps</h2>", _table2(overall, "table2 overall"),
        f'<p class="legend">{html.escape(table_legend(result.accuracy_interval))}</p>',
        "<h2>Step accuracy against the threshold</h2>", _img(curves_png, "step accuracy against threshold", "curves"),
        "<h2>e_step histograms</h2>", _img(histogram_png(result), "e_step histograms", "histogram"),
        "<h2>What-if: each error component removed</h2>",
        '<p class="legend">Step Acc@0.15d / SLA-AUC (BOP) over the evaluated samples, as measured and with one '
        "component of the estimate (translation, tilt, twist about the insertion axis) replaced by the ground "
        "truth's, in the target pose, the assembled pose, or both.</p>",
        _whatif_html(whatif_table(result)),
        "<h2>Paired comparisons</h2>", _comparisons_html(comparisons(result)),
        "<h2>Worst samples</h2>", _tiles_html(result, tiles),
        "<h2>Table 2 per step</h2>", per_step_html,
    ]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
