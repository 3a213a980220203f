"""The text of the Failures view (no viser): range parsing, row labels, the selected row's table."""

from __future__ import annotations

import re

from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.triage import Row

_RANGE = re.compile(r"^\s*([0-9.eE+-]*)\s*(?:-|to|\.\.)\s*([0-9.eE+-]*)\s*$")


def parse_range(text: str, what: str = "e_step") -> tuple[float | None, float | None]:
    """'0.15-0.5' -> (0.15, 0.5); '0.15-' -> (0.15, None); '-0.1' -> (None, 0.1); '' -> (None, None);
    '>0.2' / '<0.1' work too. ValueError with the expected form otherwise."""
    t = text.strip()
    if not t:
        return None, None
    try:
        if t[0] in "<>":
            v = float(t[1:].lstrip("="))
            return (v, None) if t[0] == ">" else (None, v)
        m = _RANGE.match(t)
        if m is None:
            raise ValueError
        lo = float(m.group(1)) if m.group(1) else None
        hi = float(m.group(2)) if m.group(2) else None
    except ValueError:
        raise ValueError(f"{what} range {text!r}: write MIN-MAX (0.15-0.5), MIN- (0.15-), -MAX or >MIN") from None
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(f"{what} range {text!r}: the minimum is above the maximum")
    return lo, hi


def row_label(rank: int, row: Row, tags: list[str]) -> str:
    """The text of a row's button."""
    result = (f"no pose ({row.failure or 'no reason given'})" if row.e_step is None
              else f"{row.e_step:.3f} {'pass' if row.passed else 'fail'}")
    tag_text = f" [{', '.join(tags)}]" if tags else ""
    return f"{rank}. {row.sample_id} (step {row.step}, {row.target}) {result}{tag_text}"


# The pose error split along the part's insertion axis (issue 17 item 1), per pose, in samples.csv.
DECOMPOSITION = (("depth_mm", "depth", "mm", ".2f"), ("lateral_mm", "lateral", "mm", ".2f"),
                 ("tilt_deg", "tilt", "deg", ".2f"), ("twist_deg", "twist", "deg", ".2f"))
DECOMPOSITION_COLUMNS = tuple(f"{pose}_{key}" for pose in ("target", "assembly") for key, *_ in DECOMPOSITION)


def column_value(row: Row, column: str) -> float | None:
    """A numeric column of a row by its samples.csv name (None: empty, or a table without it)."""
    value = getattr(row, column, None)
    return None if value is None else float(value)


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def details_markdown(row: Row, rows: list[Row]) -> str:
    """The selected row's figures as a markdown table, with the other methods' e_step on the sample."""
    others = [r for r in rows if r.sample_id == row.sample_id and r.method != row.method]
    lines = [f"**{md_code(row.sample_id)}** (step {row.step}, target {md_code(row.target)}, base {md_code(row.base)}), "
             f"method **{md_text(row.method)}**",
             "", "| figure | value |", "|---|---|",
             f"| T/A MSSD | {_num(row.mssd_target_mm, '.2f')} / {_num(row.mssd_assembly_mm, '.2f')} mm |",
             f"| e_target / e_assembly | {_num(row.e_target, '.4f')} / {_num(row.e_assembly, '.4f')} |",
             f"| e_step | {_num(row.e_step, '.4f')} ({md_text(row.outcome)}) |",
             f"| IoU target / base | {_num(row.iou_target, '.3f')} / {_num(row.iou_base, '.3f')} |",
             f"| time | {'-' if row.time_s is None else format(row.time_s * 1e3, '.0f') + ' ms'} |"]
    if any(hasattr(row, c) for c in DECOMPOSITION_COLUMNS):
        for key, name, unit, fmt in DECOMPOSITION:
            t, a = column_value(row, f"target_{key}"), column_value(row, f"assembly_{key}")
            lines.append(f"| {name} T / A | {_num(t, fmt)} / {_num(a, fmt)} {unit} |")
    if row.failure:
        lines.append(f"| failure | {md_text(row.failure, MAX_MESSAGE_CHARS)} |")
    for o in others:
        failure = ", " + o.failure if o.failure else ""
        lines.append(f"| {md_text(o.method)}: e_step | {_num(o.e_step, '.4f')} ({md_text(o.outcome + failure)}) |")
    return "\n".join(lines)
