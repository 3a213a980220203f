"""The robustness sweep: every method on a dataset read clean and through each corruption at each
severity, through the ``evaluate`` engine, and the figures that say how it degrades.

One evaluation folder per cell (``clean/``, ``<corruption>-<severity>/``), each a complete
``evaluate`` output that the Failures view opens as any other; ``robustness.json`` sums them up:
per method, corruption and severity, Step Acc@0.15d and SLA-AUC **with failures counted as misses**
(a corrupted input a method cannot give poses for is a miss, not a smaller denominator), their 95 %
intervals (Wilson's for the accuracy, the bootstrap for SLA-AUC), the drop from clean; per
method the mean corruption accuracy (mCA, over corruptions and severities) and ImageNet-C's
corruption error relative to a reference method (CE_c = sum_s (1 - acc_s,c) / sum_s (1 -
acc_ref_s,c), mCE = the mean of CE_c over corruptions).

A sweep that stops or fails keeps every cell it finished (each written atomically with its
manifest) and ``robustness.json`` as of the last one; run it again with the same ``--out`` to go
on: a finished cell (report.json of the same methods, samples and corruption) is read, not run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from pvra_viz import manifest
from pvra_viz.io import atomic_write_text, read_report_json
from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD

ROBUSTNESS_FORMAT = "pvra-viz-robustness"
ROBUSTNESS_VERSION = 1
MANIFEST_COMMAND = "robustness"
CLEAN = "clean"
ACC = f"{HEADLINE_THRESHOLD:.2f}"


def parse_severities(text: str) -> list[int]:
    """'1-5' -> [1, 2, 3, 4, 5]; '1,3,5' -> [1, 3, 5]; ValueError naming the form otherwise."""
    t = str(text).strip()
    try:
        if "-" in t:
            lo, hi = (int(x) for x in t.split("-", 1))
            out = list(range(lo, hi + 1))
        else:
            out = sorted({int(x) for x in t.split(",") if x.strip()})
    except ValueError:
        raise ValueError(f"--severities {text!r}: write a range (1-5) or a list (1,3,5) of 1 .. 5") from None
    if not out or any(not 1 <= s <= 5 for s in out):
        raise ValueError(f"--severities {text!r}: severities are 1 .. 5 (0 is the clean run, always made)")
    return out


def cell_name(corruption: str | None, severity: int = 0) -> str:
    return CLEAN if corruption is None or severity == 0 else f"{corruption}-{severity}"


@dataclass
class Cell:
    """The figures of one method on one (corruption, severity)."""

    n: int
    acc: float | None
    acc_ci: list[float] | None
    sla_auc: float | None
    sla_auc_ci: list[float] | None
    evaluated: int

    def to_json(self) -> dict:
        return {"n": self.n, "evaluated": self.evaluated, "step_acc": self.acc, "step_acc_ci95": self.acc_ci,
                "sla_auc": self.sla_auc, "sla_auc_ci95": self.sla_auc_ci}


def cell_of(summary: dict) -> Cell:
    """A Table 2 summary (summarise's dict) as a robustness cell: the with-failures figures."""
    acc = summary["step_acc"][ACC]
    sla = summary["sla_auc"]["bop"]
    return Cell(summary["samples"], acc["with_failures"], acc.get("with_failures_ci95"), sla["with_failures"],
                sla.get("with_failures_ci95"), summary["evaluated"])


@dataclass
class RobustnessResult:
    dataset: str
    methods: list[str]
    reference: str
    corruptions: list[str]
    severities: list[int]
    seed: int
    cells: dict[str, dict[str, Cell]] = field(default_factory=dict)  # cell name -> method -> Cell
    folders: dict[str, str] = field(default_factory=dict)  # cell name -> its evaluation folder (relative)
    elapsed_s: float = 0.0
    stopped: bool = False

    def cell(self, method: str, corruption: str | None, severity: int = 0) -> Cell | None:
        return self.cells.get(cell_name(corruption, severity), {}).get(method)

    def drop(self, method: str, corruption: str, severity: int) -> float | None:
        clean, c = self.cell(method, None), self.cell(method, corruption, severity)
        if clean is None or c is None or clean.acc is None or c.acc is None:
            return None
        return c.acc - clean.acc

    def mean_corruption_accuracy(self, method: str) -> float | None:
        accs = [c.acc for name in self.corruptions for s in self.severities
                if (c := self.cell(method, name, s)) is not None and c.acc is not None]
        return sum(accs) / len(accs) if accs else None

    def corruption_error(self, method: str, corruption: str) -> float | None:
        """ImageNet-C's CE: the method's summed error over the severities over the reference's."""
        mine, ref = [], []
        for s in self.severities:
            a, r = self.cell(method, corruption, s), self.cell(self.reference, corruption, s)
            if a is None or r is None or a.acc is None or r.acc is None:
                return None
            mine.append(1 - a.acc)
            ref.append(1 - r.acc)
        if sum(ref) == 0:
            return None  # the reference never errs: no ratio to take
        return sum(mine) / sum(ref)

    def mce(self, method: str) -> float | None:
        ces = [self.corruption_error(method, c) for c in self.corruptions]
        ces = [c for c in ces if c is not None]
        return sum(ces) / len(ces) if ces else None

    def to_json(self) -> dict:
        from pvra_viz.datasets.corruptions import CORRUPTIONS, describe_level

        return {
            "format": ROBUSTNESS_FORMAT, "version": ROBUSTNESS_VERSION, "dataset": self.dataset,
            "methods": self.methods, "reference": self.reference, "seed": self.seed,
            "severities": self.severities, "stopped": self.stopped, "elapsed_s": round(self.elapsed_s, 3),
            "figures": "Step Acc@0.15d and SLA-AUC (BOP) over every sample, each failure a miss; step_acc_ci95: "
                       "Wilson's interval, sla_auc_ci95: percentile bootstrap",
            "corruptions": {name: {"family": CORRUPTIONS[name].family,
                                   "levels": {str(s): describe_level(CORRUPTIONS[name], s) for s in self.severities}}
                            for name in self.corruptions},
            "folders": self.folders,
            "cells": {cell: {m: c.to_json() for m, c in by.items()} for cell, by in self.cells.items()},
            "summary": {m: {"clean": None if self.cell(m, None) is None else self.cell(m, None).acc,
                            "mean_corruption_accuracy": self.mean_corruption_accuracy(m), "mce": self.mce(m),
                            "ce": {c: self.corruption_error(m, c) for c in self.corruptions}}
                        for m in self.methods},
        }

    @staticmethod
    def from_json(data: dict) -> "RobustnessResult":
        r = RobustnessResult(data["dataset"], list(data["methods"]), data["reference"], list(data["corruptions"]),
                             list(data["severities"]), int(data.get("seed", 0)), folders=dict(data.get("folders", {})),
                             elapsed_s=float(data.get("elapsed_s", 0.0)), stopped=bool(data.get("stopped")))
        for cell, by in data.get("cells", {}).items():
            r.cells[cell] = {m: Cell(c["n"], c["step_acc"], c["step_acc_ci95"], c["sla_auc"], c["sla_auc_ci95"],
                                     c.get("evaluated", 0)) for m, c in by.items()}
        return r


def load_robustness(folder: str | Path) -> RobustnessResult:
    """A robustness folder read back; ValueError naming the file and field otherwise."""
    path = Path(folder) / "robustness.json"
    data = read_report_json(folder, "robustness.json", ROBUSTNESS_FORMAT, "pvra-viz robustness")
    try:
        return RobustnessResult.from_json(data)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: field {e} is missing or malformed") from None


def _finished(folder: Path, dataset, methods: Sequence, n_samples: int, corruption: dict | None) -> object | None:
    """The EvaluationResult of a cell folder a previous run finished on this dataset (its folder and
    split) with these methods (names and --pred texts), samples and corruption, else None."""
    from pvra_viz.metrics.report import load_evaluation

    try:
        result = load_evaluation(folder)
    except (ValueError, OSError, KeyError, TypeError):
        return None
    if result.stopped or result.n_samples != n_samples or result.n_done != n_samples:
        return None
    if result.method_names != [m.name for m in methods] or result.corruption != corruption:
        return None
    if Path(result.dataset).resolve() != Path(dataset.root).resolve() or result.split != getattr(dataset, "split", None):
        return None
    if [m.spec for m in result.methods] != [m.spec for m in methods]:  # another checkpoint under the same name
        return None
    return result


def _check_resumable(out: Path, dataset, names: list[str], seed: int) -> None:
    """A folder holding another sweep (another dataset, methods or seed) is refused, not mixed in."""
    if not (out / "robustness.json").is_file():
        return
    try:
        had = load_robustness(out)
    except ValueError:
        return  # unreadable: every cell is checked on its own, and robustness.json is rewritten
    if Path(had.dataset).resolve() != Path(dataset.root).resolve() or had.methods != names or had.seed != seed:
        raise ValueError(f"{out / 'robustness.json'}: {out} holds a sweep of {had.dataset} with {', '.join(had.methods)} "
                         f"(seed {had.seed}), not of {dataset.root} with {', '.join(names)} (seed {seed}): choose "
                         "another --out, or move that one aside")


ProgressFn = Callable[[str, int, int], None]


def check_inputs(dataset, keys, corruptions: Sequence[str]) -> None:
    """CorruptionError naming the first corruption the dataset cannot take (what it lacks, from its
    first readable sample), before anything runs."""
    from pvra_viz.datasets import SampleError
    from pvra_viz.datasets.corruptions import CorruptionError, get_corruption, missing_input

    for key in keys[:5]:
        try:
            sample = dataset.sample(*key)
        except SampleError:
            continue
        for name in corruptions:
            missing = missing_input(get_corruption(name), sample)
            if missing is not None:
                raise CorruptionError(f"{missing}: leave {name} out (--corruptions)")
        return


def sweep(dataset, methods: Sequence, out: str | Path, corruptions: Sequence[str], severities: Sequence[int],
          limit: int | None = None, reference: str | None = None, seed: int = 0, jobs: int = 1,
          allow_plugins: bool = False, progress: ProgressFn | None = None, stop=None,
          on_cell: Callable[[RobustnessResult], None] | None = None) -> RobustnessResult:
    """Evaluate ``methods`` (resolved Method objects) on ``dataset`` clean and through every
    corruption and severity; write each cell's evaluation folder and ``robustness.json`` under
    ``out`` (after every cell). ``progress(cell, done, total)``: per sample of the current cell."""
    from pvra_viz.datasets.corrupted import CorruptedDataset
    from pvra_viz.datasets.corruptions import get_corruption
    from pvra_viz.metrics.evaluate import _stop_requested, evaluate, select_keys
    from pvra_viz.metrics.report import check_output_dir, write_report

    t0 = time.perf_counter()
    out = Path(out)
    for name in corruptions:
        get_corruption(name)
    names = [m.name for m in methods]
    reference = reference or names[0]
    if reference not in names:
        raise ValueError(f"--reference {reference!r} is not one of the methods ({', '.join(names)})")
    if not (out / "robustness.json").is_file():  # a folder with one is resumed, not replaced
        manifest.check_replaceable(out, MANIFEST_COMMAND, "pvra-viz robustness")
    _check_resumable(out, dataset, names, seed)
    out.mkdir(parents=True, exist_ok=True)
    keys = select_keys(dataset, None, limit)
    check_inputs(dataset, keys, corruptions)
    result = RobustnessResult(str(dataset.root), names, reference, list(corruptions), list(severities), seed)
    plan = [(None, 0)] + [(c, s) for c in corruptions for s in severities]
    for corruption, severity in plan:
        if _stop_requested(stop):
            result.stopped = True
            break
        name = cell_name(corruption, severity)
        folder = out / name
        read = dataset if corruption is None else CorruptedDataset(dataset, corruption, severity, seed)
        spec = None if corruption is None else {"name": corruption, "severity": severity, "seed": seed}
        done = _finished(folder, dataset, methods, len(keys), spec)
        if done is None:
            check_output_dir(folder)
            done = evaluate(read, list(methods), limit=limit, jobs=jobs, stop=stop, allow_plugins=allow_plugins,
                            progress=None if progress is None else (lambda d, n, name=name: progress(name, d, n)))
            if done.stopped:
                result.stopped = True
                break
            write_report(done, folder)
        overall = done.overall()
        result.cells[name] = {m: cell_of(overall[m]) for m in names}
        result.folders[name] = name
        result.elapsed_s = time.perf_counter() - t0
        write_summary(result, out, pictures=False)  # robustness.json after every cell: what a resume reads
        if on_cell is not None:
            on_cell(result)
    result.elapsed_s = time.perf_counter() - t0
    write_summary(result, out)
    return result


def write_summary(result: RobustnessResult, out: Path, pictures: bool = True) -> None:
    """robustness.json and robustness.md, and with ``pictures`` the curves and robustness.html
    (matplotlib: a second a figure, so drawn once at the end, not after every cell), atomically,
    then the manifest."""
    from pvra_viz.io import atomic_write_bytes
    from pvra_viz.metrics.robustness_report import robustness_curves_png, robustness_html, robustness_markdown

    atomic_write_text(out / "robustness.json", json.dumps(result.to_json(), indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "robustness.md", robustness_markdown(result))
    if pictures:
        curves = robustness_curves_png(result)
        atomic_write_bytes(out / "robustness_curves.png", curves)
        atomic_write_text(out / "robustness.html", robustness_html(result, curves))
    manifest.record_folder(out, MANIFEST_COMMAND)
