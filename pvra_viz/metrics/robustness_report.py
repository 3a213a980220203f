"""robustness.md, robustness.html and the curves of a robustness sweep
(:class:`~pvra_viz.metrics.robustness.RobustnessResult`): the same tables in both, text from files
escaped (markdown through :mod:`pvra_viz.markup`, HTML through ``html.escape``)."""

from __future__ import annotations

import html
import io

from pvra_viz.markup import md_code, md_document, md_text
from pvra_viz.metrics.report_html import STYLE, _img, _table

LEGEND = ("Step Acc@0.15d over every sample with each failure counted as a miss (a corrupted input a method "
          "gives no pose for is a miss), with Wilson's 95 % interval; in brackets the drop from clean. "
          "mCA: the mean of the accuracies over every corruption and severity. CE: ImageNet-C's corruption "
          "error, the method's summed error (1 - accuracy) over the severities over the reference method's; "
          "mCE: its mean over corruptions (below 1: more robust than the reference).")


def _acc(cell) -> str:
    if cell is None or cell.acc is None:
        return "-"
    ci = f" [{cell.acc_ci[0]:.2f}, {cell.acc_ci[1]:.2f}]" if cell.acc_ci else ""
    return f"{cell.acc:.3f}{ci}"


def _f(x, fmt: str = ".3f") -> str:
    return "-" if x is None else format(x, fmt)


def summary_rows(result) -> list[list[str]]:
    """One row per method: clean accuracy, mCA, mCE against the reference."""
    return [[m, _acc(result.cell(m, None)), _f(result.mean_corruption_accuracy(m)), _f(result.mce(m), ".2f")]
            for m in result.methods]


def method_rows(result, method: str) -> list[list[str]]:
    """Per corruption: the accuracy at each severity with its drop, and the CE."""
    from pvra_viz.datasets.corruptions import CORRUPTIONS

    rows = []
    for name in result.corruptions:
        cells = []
        for s in result.severities:
            c = result.cell(method, name, s)
            drop = result.drop(method, name, s)
            cells.append(_acc(c) + ("" if drop is None else f" ({drop:+.3f})"))
        rows.append([name, CORRUPTIONS[name].family, *cells, _f(result.corruption_error(method, name), ".2f")])
    return rows


def _header(result, reference: str) -> list[str]:
    return ["corruption", "family", *[f"severity {s}" for s in result.severities], f"CE (ref. {reference})"]


def levels_rows(result) -> list[list[str]]:
    from pvra_viz.datasets.corruptions import CORRUPTIONS, describe_level

    return [[name, *[describe_level(CORRUPTIONS[name], s) for s in result.severities]] for name in result.corruptions]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table whose first column (a method or corruption name, from a file or the
    command line) is escaped; the header (the caller escapes a name in it) and the other cells
    are text and figures made here."""
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join([md_text(row[0]), *row[1:]]) + " |" for row in rows])


def robustness_markdown(result) -> str:
    lines = [f"# Robustness: {md_text(result.dataset)}", "",
             f"Dataset {md_code(result.dataset)}; methods {md_text(', '.join(result.methods))}; reference "
             f"{md_text(result.reference)}; severities {', '.join(map(str, result.severities))}; seed {result.seed}; "
             f"{len(result.cells)} of {1 + len(result.corruptions) * len(result.severities)} cells"
             + (" (stopped early: run the same command again to go on)" if result.stopped else "")
             + f" in {result.elapsed_s:.0f} s.", "", "## Summary", ""]
    ref = md_text(result.reference)
    lines += _md_table(["method", "clean Step Acc@0.15d", "mCA", f"mCE (ref. {ref})"], summary_rows(result))
    lines += ["", LEGEND, "", "![accuracy against severity](robustness_curves.png)", ""]
    for m in result.methods:
        lines += [f"## {md_text(m)}", ""] + _md_table(_header(result, ref), method_rows(result, m)) + [""]
    lines += ["## What each severity means", ""] + _md_table(["corruption", *[f"severity {s}" for s in result.severities]],
                                                             levels_rows(result))
    lines += ["", "Each cell's evaluation (samples.csv, report.md, report.html) is in the folder named "
              "`<corruption>-<severity>/` (clean: `clean/`); open it in the Failures view.", ""]
    return md_document("\n".join(lines))


def robustness_curves_png(result) -> bytes:
    """Step Acc@0.15d against severity (0 = clean), one panel per family, every method in its own
    colour and every corruption of the family in its own line style."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from pvra_viz.datasets.corruptions import CORRUPTIONS

    families = list(dict.fromkeys(CORRUPTIONS[c].family for c in result.corruptions)) or ["-"]
    cols = min(3, len(families))
    rows = -(-len(families) // cols)
    fig = Figure(figsize=(4.6 * cols, 3.4 * rows), dpi=100)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    styles = ["-", "--", ":", "-.", (0, (5, 1)), (0, (1, 1)), (0, (3, 1, 1, 1))]
    colours = [f"C{i}" for i in range(10)]
    xs = [0, *result.severities]
    from matplotlib.lines import Line2D

    for ax, family in zip(axes, families):
        names = [c for c in result.corruptions if CORRUPTIONS[c].family == family]
        for mi, m in enumerate(result.methods):
            clean = result.cell(m, None)
            for ci, name in enumerate(names):
                ys = [None if clean is None else clean.acc] + [getattr(result.cell(m, name, s), "acc", None)
                                                               for s in result.severities]
                pts = [(x, y) for x, y in zip(xs, ys) if y is not None]
                if pts:
                    ax.plot(*zip(*pts), color=colours[mi % 10], linestyle=styles[ci % len(styles)], marker="o",
                            markersize=3, linewidth=1.4)
        # The panel's legend names its corruptions by line style; the methods' colours are the figure's.
        ax.legend([Line2D([], [], color="0.3", linestyle=styles[ci % len(styles)]) for ci in range(len(names))],
                  names, fontsize=7, loc="lower left", framealpha=0.8)
        ax.set_title(family, fontsize=10)
        ax.set_xlabel("severity (0 = clean)")
        ax.set_ylim(0, 1.02)
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
    for ax in axes[len(families):]:
        ax.set_visible(False)
    axes[0].set_ylabel("Step Acc@0.15d (failures as misses)")
    fig.legend([Line2D([], [], color=colours[i % 10], linewidth=2) for i in range(len(result.methods))], result.methods,
               loc="upper center", ncol=max(1, len(result.methods)), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def robustness_html(result, curves_png: bytes) -> str:
    title = f"Robustness: {result.dataset}"
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>Methods {html.escape(', '.join(result.methods))}; reference {html.escape(result.reference)}; "
            f"severities {', '.join(map(str, result.severities))}; seed {result.seed}; {len(result.cells)} cells"
            + (" (stopped early)" if result.stopped else "") + f" in {result.elapsed_s:.0f} s.</p>",
            "<h2>Summary</h2>",
            _table(["method", "clean Step Acc@0.15d", "mCA", f"mCE (ref. {result.reference})"], summary_rows(result),
                   "robustness summary"),
            f'<p class="legend">{html.escape(LEGEND)}</p>',
            _img(curves_png, "accuracy against severity", "curves")]
    for m in result.methods:
        body += [f"<h2>{html.escape(m)}</h2>",
                 _table(_header(result, result.reference), method_rows(result, m), "robustness method")]
    body += ["<h2>What each severity means</h2>",
             _table(["corruption", *[f"severity {s}" for s in result.severities]], levels_rows(result), "levels")]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
