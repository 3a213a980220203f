"""The files ``pvra-viz evaluate`` writes, and reading them back.

Into the output folder:

- ``samples.csv``: one row per sample and method (:data:`SAMPLES_COLUMNS`); empty cells where a
  figure is missing (no pose, no roles), ``failure`` / ``roles_failure`` saying why.
- ``report.json``: what was evaluated (dataset, kit, steps, methods and their specs), the
  definitions used, Table 2's figures overall and per step, the unreadable samples.
- ``report.md``: the paper's Table 2 layout (one column per method) overall and per step.
- ``curves.png``: step accuracy against the threshold (0 to 0.50 d) per method.
- ``report.html``: all of it in one self-contained page (:mod:`~pvra_viz.metrics.report_html`).
  Table 2's rows and legend, shared by report.md, report.html and the terminal, are
  :mod:`~pvra_viz.metrics.tables`.

Every figure of Table 2 carries its 95 % bootstrap interval (``ci95`` beside ``value``); report.json
and report.md also hold the what-if table (:mod:`~pvra_viz.metrics.whatif`) and the paired
comparison of every two methods (:mod:`~pvra_viz.metrics.intervals`).

A folder is written only if it is empty, new, or holds a previous evaluation's files and nothing
else (then they are replaced); every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pvra_viz import manifest
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_document, md_text
from pvra_viz.io import atomic_write_bytes, atomic_write_text, read_report_json
from pvra_viz.metrics.accuracy import AUC_MAX, HEADLINE_THRESHOLD, accuracy_curve
from pvra_viz.metrics.errors import DECOMPOSITION_FIELDS, ROLE_FIELDS, WHATIF_FIELDS, SampleScore
from pvra_viz.metrics.evaluate import EvaluationResult, MethodInfo
from pvra_viz.metrics.intervals import N_RESAMPLES, comparison_markdown
from pvra_viz.metrics.report_html import report_html
from pvra_viz.metrics.tables import comparisons, format_table, table_legend
from pvra_viz.metrics.whatif import whatif_markdown, whatif_table

REPORT_FORMAT = "pvra-viz-evaluation"
REPORT_VERSION = 1
OUTPUT_FILES = ("report.md", "report.json", "samples.csv", "curves.png", "report.html")
SAMPLES_COLUMNS = ("sample_id", "method", "step", "target", "base", "mssd_target_mm", "mssd_assembly_mm",
                   "e_target", "e_assembly", "e_step", "pass", "iou_target", "iou_base", "ssa", "time_s",
                   "failure", "roles_failure", "readable", "diameter_mm") + DECOMPOSITION_FIELDS + WHATIF_FIELDS + ROLE_FIELDS
FIRST_AUC = "bop"
MANIFEST_COMMAND = "evaluation"  # the manifest .pvra-viz-evaluation.json

DEFINITIONS = {
    "mssd": "BOP's MSSD: min over the part's declared symmetries (discrete, and continuous ones exactly, not "
            "discretised) of the max over the model's vertices of ||T_est x - T_gt S x||, mm",
    "e_target": "MSSD(T_est_target, T_gt_target) / d, d = the target's diameter",
    "e_assembly": "MSSD(T_est_assembled, T_gt_assembled) / d, T_gt_assembled = T_cam_base @ T_base_target",
    "e_step": "(e_target + e_assembly) / 2",
    "step_acc": "fraction of samples with e_step < k, k = 0.05, 0.10, 0.15 (headline), 0.20",
    "auc": "area under accuracy(threshold) for thresholds 0 .. 0.50 d, normalised to 1; 'bop' (shown first): "
           "the mean of the accuracies at 0.05, 0.10, ..., 0.50; 'integral': the exact area, mean(max(0.5 - e, 0) / 0.5)",
    "target_auc": "AUC of e_target", "assembly_auc": "AUC of e_assembly", "sla_auc": "AUC of e_step",
    "ssa": "(IoU_target + IoU_base) / 2 over the points the method labelled, averaged over the samples; a role "
           "absent from both ground truth and prediction is left out of that sample's mean",
    "samples": "samples the method gave both poses for, of the readable samples",
    "with_failures": "the same figure over every readable sample, each failure counted as a miss",
    "ci95": "95 % interval of the figure beside it: for an accuracy (a proportion) the interval named in "
            "'intervals.accuracy' (Wilson's score interval, or Clopper-Pearson's exact one); for an AUC and SSA the "
            f"percentile bootstrap, the samples drawn with replacement {N_RESAMPLES} times (seeded: the same every "
            "run), the figure computed on each draw",
    "evaluated": "samples with both poses: every accuracy and AUC 'value' of a column is over these samples; "
                 "evaluated_target / evaluated_assembly count the samples with each pose",
    "insertion_axis": "the target's insertion axis (kit spec 'insertion_axis', part frame; default its symmetry axis, "
                      "else z); pose errors inv(T_gt) @ T_est are split along it about the part's centre",
    "depth_mm": "signed translation of the part's centre along the insertion axis", "lateral_mm": "translation across it",
    "tilt_deg": "angle between the insertion axis and its estimated direction",
    "twist_deg": "rotation about the axis (swing-twist split), the smallest under the discrete symmetries; "
                 "empty for a continuous symmetry about the axis",
    "whatif": "Step Acc@0.15d and SLA-AUC (BOP) over the evaluated samples with one component (translation, tilt, "
              "twist) of the estimate replaced by the ground truth's in the target pose, the assembled pose or both",
    "comparisons": "B - A on the samples both scored (failures as misses), paired-bootstrap ci95; fixed_by_b: "
                   "failing in A and passing in B, broken_by_b: the reverse",
}


# An output folder evaluate will not write into (the message says why); see pvra_viz/manifest.py.
OutputDirError = manifest.OutputDirError


# ---------------------------------------------------------------------------------------------
# The output folder


def check_output_dir(out_dir: str | Path) -> Path:
    """The folder, if evaluate may write into it: new, empty, or a previous evaluation's output
    (it holds evaluate's manifest and only the files that lists, unchanged); see pvra_viz/manifest.py."""
    return manifest.check_replaceable(out_dir, MANIFEST_COMMAND, "pvra-viz evaluate")


def write_report(result: EvaluationResult, out_dir: str | Path, tiles: dict | None = None) -> dict[str, Path]:
    """Write samples.csv, report.json, report.md, curves.png and report.html; returns their paths by
    name. ``tiles``: the worst samples' images for report.html (:func:`report_html.worst_tiles`)."""
    out = check_output_dir(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    overall, per_step = result.overall(), result.per_step()
    paths = {name: out / name for name in OUTPUT_FILES}
    atomic_write_text(paths["samples.csv"], samples_csv_text(result.scores))
    atomic_write_text(paths["report.json"], json.dumps(report_json(result, overall, per_step), indent=1, allow_nan=False) + "\n")
    atomic_write_text(paths["report.md"], report_markdown(result, overall, per_step))
    curves = curves_png(result)
    atomic_write_bytes(paths["curves.png"], curves)
    atomic_write_text(paths["report.html"], report_html(result, overall, per_step, curves, tiles))
    manifest.record_folder(out, MANIFEST_COMMAND)  # lists what is in the folder now: every file written above
    return paths


# ---------------------------------------------------------------------------------------------
# samples.csv


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "" if not math.isfinite(value) else repr(value)  # shortest text that reads back exactly
    return str(value)


def samples_csv_text(scores: list[SampleScore]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SAMPLES_COLUMNS)
    for s in scores:
        d = s.to_dict()
        d["pass"] = s.passed
        w.writerow([_cell(d[c]) for c in SAMPLES_COLUMNS])
    return buf.getvalue()


def read_samples_csv(path: str | Path) -> list[SampleScore]:
    """The scores of a samples.csv written by :func:`write_report`; ValueError naming file and line."""
    path = Path(path)
    floats = {"mssd_target_mm", "mssd_assembly_mm", "e_target", "e_assembly", "e_step", "iou_target", "iou_base",
              "ssa", "time_s", "diameter_mm", *DECOMPOSITION_FIELDS, *WHATIF_FIELDS}
    ints = set(ROLE_FIELDS)
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        try:
            return _scores_of(path, reader, floats, ints)
        except csv.Error as e:  # a cell over the csv module's limit (128 KiB), a stray NUL
            # The DictReader's own line_num is set after a row is read: its csv.reader's says where it failed.
            raise ValueError(f"{path}: line {reader.reader.line_num}: not a readable table ({e})") from None


def _scores_of(path: Path, reader, floats: set, ints: set) -> list[SampleScore]:
    """The rows of a samples.csv reader as scores (see read_samples_csv)."""
    missing = [c for c in ("sample_id", "method", "step", "e_step") if c not in (reader.fieldnames or [])]
    if missing:
        raise ValueError(f"{path}: line 1: missing columns {', '.join(missing)} (not an evaluate samples.csv)")
    out = []
    for lineno, row in enumerate(reader, start=2):
        try:
            d = {k: (float(v) if v else None) if k in floats else (int(v) if v else None) if k in ints else (v or None)
                 for k, v in row.items() if k in SAMPLES_COLUMNS}
            d["step"] = int(row["step"])
            d["readable"] = row.get("readable", "1") != "0"
            d.pop("pass", None)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: line {lineno}: {e}") from None
        bad = next((k for k in floats if isinstance(d.get(k), float) and not math.isfinite(d[k])), None)
        if bad is not None:
            raise ValueError(f"{path}: line {lineno} (sample {row.get('sample_id')!r}, method {row.get('method')!r}): "
                             f"column {bad!r} is {row[bad]!r}; leave the cell empty where there is no figure "
                             "(a sample without a pose)")
        out.append(SampleScore.from_dict(d))
    return out


# ---------------------------------------------------------------------------------------------
# report.json


def report_json(result: EvaluationResult, overall: dict | None = None, per_step: dict | None = None) -> dict:
    overall = result.overall() if overall is None else overall
    per_step = result.per_step() if per_step is None else per_step
    return {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "dataset": result.dataset, "layout": result.layout, "split": result.split, "kit": result.kit,
        "steps": result.steps, "limit": result.limit, "n_samples": result.n_samples,
        "n_scored": result.n_done, "stopped": result.stopped, "elapsed_s": round(result.elapsed_s, 3),
        "methods": [vars(m) for m in result.methods],
        "auc_shown_first": FIRST_AUC, "definitions": DEFINITIONS,
        "corruption": result.corruption,
        "intervals": {"accuracy": result.accuracy_interval, "other": "percentile bootstrap",
                      "n_resamples": N_RESAMPLES, "confidence": 0.95},
        "overall": overall, "per_step": {str(t): v for t, v in per_step.items()},
        "unreadable": result.unreadable,
        "whatif": whatif_table(result),
        "comparisons": comparisons(result),
    }


def load_evaluation(out_dir: str | Path) -> EvaluationResult:
    """An evaluation folder read back (report.json + samples.csv), e.g. for the viewer."""
    out = Path(out_dir)
    path = out / "report.json"
    report = read_report_json(out, "report.json", REPORT_FORMAT, "pvra-viz evaluate")
    if report.get("version", 0) > REPORT_VERSION:
        raise ValueError(f"{path}: report version {report['version']} is newer than this pvra-viz reads ({REPORT_VERSION})")
    try:
        return EvaluationResult(
            dataset=report["dataset"], layout=report["layout"], split=report.get("split"), kit=report["kit"],
            steps=list(report["steps"]), limit=report.get("limit"),
            methods=[MethodInfo(**m) for m in report["methods"]], scores=read_samples_csv(out / "samples.csv"),
            n_samples=report["n_samples"], unreadable=dict(report.get("unreadable", {})),
            stopped=bool(report.get("stopped")), elapsed_s=float(report.get("elapsed_s", 0.0)),
            accuracy_interval=_accuracy_interval(report, path),
            corruption=report.get("corruption") if isinstance(report.get("corruption"), dict) else None)
    except (KeyError, TypeError) as e:  # a hand-edited or truncated report.json
        raise ValueError(f"{path}: field {e} is missing or malformed") from None


def _accuracy_interval(report: dict, path: Path) -> str:
    from pvra_viz.metrics.intervals import ACCURACY_INTERVALS

    value = (report.get("intervals") or {}).get("accuracy", "wilson") if isinstance(report.get("intervals"), dict) \
        else "wilson"
    if value not in ACCURACY_INTERVALS:
        raise ValueError(f"{path}: field 'intervals.accuracy' is {value!r}; expected one of {', '.join(ACCURACY_INTERVALS)}")
    return value


# ---------------------------------------------------------------------------------------------
# report.md (Table 2 itself: pvra_viz/metrics/tables.py)


def non_finite_rows_markdown(result: EvaluationResult, limit: int = 50) -> list[str]:
    """The samples whose row in a prediction file held a NaN or inf (each one a failure, the rest
    of the file scored): every one listed with the file, line and column, so the file can be fixed."""
    from pvra_viz.predictors.records import NON_FINITE

    bad = [s for s in result.scores if s.failure and NON_FINITE in s.failure]
    if not bad:
        return []
    lines = ["", f"{len(bad)} prediction row(s) held a NaN or inf and were not scored (each counts as that "
                 "sample's failure):", ""]
    lines += [f"- {md_code(s.sample_id)} ({md_text(s.method)}): {md_text(s.failure, MAX_MESSAGE_CHARS)}" for s in bad[:limit]]
    if len(bad) > limit:
        lines.append(f"- ... and {len(bad) - limit} more (samples.csv, column 'failure')")
    return lines


def report_markdown(result: EvaluationResult, overall: dict, per_step: dict) -> str:
    split = f", split {result.split}" if result.split else ""
    corrupted = (f" read through the corruption {md_code(result.corruption['name'])} at severity "
                 f"{int(result.corruption['severity'])} (seed {int(result.corruption.get('seed', 0))})"
                 if result.corruption else "")
    lines = [f"# Evaluation: {md_text(Path(result.dataset).name)}", "",
             f"Dataset {md_code(result.dataset)} ({md_text(result.layout + split)}){corrupted}, "
             f"kit {md_code(result.kit)}, steps {', '.join(map(str, result.steps)) or '-'}; "
             f"{result.n_done} of {result.n_samples} samples scored"
             + (" (stopped early)" if result.stopped else "") + f" in {result.elapsed_s:.1f} s.", ""]
    lines += ["| method | given as |", "|---|---|"]
    lines += [f"| {md_text(m.name)} | {md_code(m.spec or m.source)} ({md_text(m.kind)}) |" for m in result.methods]
    lines += ["", "## All steps", ""] + format_table(overall) + ["", table_legend(result.accuracy_interval), ""]
    if result.unreadable:
        lines += [f"{len(result.unreadable)} sample(s) could not be read and count for no method:", ""]
        lines += [f"- {md_code(sid)}: {md_text(err, MAX_MESSAGE_CHARS)}" for sid, err in list(result.unreadable.items())[:20]]
        lines += [""]
    lines += ["## Failures", ""]
    for m, summ in overall.items():
        fails = summ["failures"]
        n = sum(fails.values())
        lines.append(f"- **{md_text(m)}**: {n} sample(s) without a step error" + (":" if n else ""))
        lines += [f"  - {count} x {md_text(reason, MAX_MESSAGE_CHARS)}" for reason, count in list(fails.items())[:10]]
        roles = summ["roles_failures"]
        if summ["evaluated_roles"] and roles:  # a method with roles that lacks them somewhere
            lines.append(f"  - roles not scored on {sum(roles.values())} sample(s): "
                         + "; ".join(f"{count} x {md_text(reason)}" for reason, count in list(roles.items())[:5]))
    lines += non_finite_rows_markdown(result)
    for t, summaries in per_step.items():
        lines += ["", f"## Step {t}", ""] + format_table(summaries)
    lines += ["", "## What-if: each error component removed", "",
              "Step Acc@0.15d / SLA-AUC (BOP) over the evaluated samples, as measured and with one component of "
              "the estimate replaced by the ground truth's (in the target pose, the assembled pose, or both).", ""]
    lines += whatif_markdown(whatif_table(result))
    pairs = comparisons(result)
    if pairs:
        lines += ["## Paired comparisons", ""] + comparison_markdown(pairs) + [""]
    lines += ["", "![step accuracy against threshold](curves.png)", ""]
    return md_document("\n".join(lines))


# ---------------------------------------------------------------------------------------------
# curves.png


def curves_png(result: EvaluationResult) -> bytes:
    """Step accuracy against threshold (0 to 0.50 d) per method: over the evaluated samples, and
    with failures counted as misses."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    thresholds = np.linspace(0.0, AUC_MAX, 201)
    fig = Figure(figsize=(10, 4.2), dpi=110)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, with_failures in zip(axes, (False, True)):
        for m in result.method_names:
            scores = [s for s in result.scores_of(m) if s.readable]
            e = [np.inf if s.e_step is None else s.e_step for s in scores] if with_failures else \
                [s.e_step for s in scores if s.e_step is not None]
            if not e:
                continue
            ax.plot(thresholds, accuracy_curve(e, thresholds), label=f"{m} (n = {len(e)})", linewidth=1.8)
        ax.axvline(HEADLINE_THRESHOLD, color="0.6", linestyle="--", linewidth=0.8)
        ax.set_xlim(0, AUC_MAX)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("threshold on e_step (fraction of the target's diameter)")
        ax.set_title("failures counted as misses" if with_failures else "evaluated samples")
        ax.grid(alpha=0.3)
        if ax.get_lines()[:-1]:  # a curve besides the threshold line (no method may have evaluated any sample)
            ax.legend(loc="lower right", fontsize=8)
    axes[0].set_ylabel("step accuracy")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
