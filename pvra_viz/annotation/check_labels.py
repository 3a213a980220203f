"""Checking the labels of a dataset (``pvra-viz check-labels``): every ground-truth pose snapped
to the depth and compared with it, ranked so that a wrong label is found before a network is
blamed for it (FiftyOne's "mistakenness", for poses).

Per pose: how far Snap moves it (MSSD, symmetry-aware, mm and x the part's diameter d) and how
well the depth agrees with it before and after (:mod:`pvra_viz.annotation.quality`). The
*suspicion* is the larger of the move over ``MOVE_FLAG_D`` and the disagreement (1 - agreement)
over ``DISAGREE_FLAG``; a pose at 1 or more is flagged. A pose Snap refuses to move (past its
bound) is still caught by the disagreement.
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass

from pvra_viz.annotation.quality import depth_agreement
from pvra_viz.annotation.snap import Snapper
from pvra_viz.datasets.gt_info import ModelCaster, distance_image
from pvra_viz.datasets.sample import SampleError

MOVE_FLAG_D = 0.05     # a snap that moves a label by 5 % of d (the paper's finest threshold)
DISAGREE_FLAG = 0.30   # depth that contradicts 30 % of the pixels the label puts the part on


@dataclass
class LabelCheck:
    sample_id: str
    step: int
    part: str
    role: str                  # target, base, assembled (on the base already) or loose (still to come)
    suspicion: float
    flagged: bool
    move_mm: float | None      # MSSD between the label and its snap
    move_d: float | None
    agreement_before: float | None
    agreement_after: float | None
    residual_before_mm: float | None
    residual_after_mm: float | None
    visib_fract: float
    points: int
    snap: str                  # what the snap did, in words


COLUMNS = tuple(LabelCheck.__dataclass_fields__)


def _role(kit, step: int, part: str) -> str:
    st = kit.step(step)
    if part == st.target:
        return "target"
    if part == st.base:
        return "base"
    return "assembled" if part in st.assembled else "loose"


def check_sample(sample, snapper: Snapper, casters: dict) -> list[LabelCheck]:
    """Every ground-truth pose of one sample, checked."""
    from pvra_viz.metrics.mssd import mssd_mm

    kit = sample.kit
    dist = distance_image(sample.depth_m.astype(float) * 1000.0, sample.K)
    out = []
    for part_name, T in sample.T_cam_part.items():
        part = kit.parts[part_name]
        caster = casters.setdefault(part_name, ModelCaster.of_mesh(part.mesh))
        before = depth_agreement(caster, T, sample.K, sample.depth_m, dist_observed_mm=dist)
        d_mm = part.diameter_m * 1000.0
        if before.rendered == 0:
            out.append(LabelCheck(sample.id, sample.step, part_name, _role(kit, sample.step, part_name), 0.0, False,
                                  None, None, None, None, None, None, 0.0, 0, "outside the image: not checked"))
            continue
        snap = snapper.snap(sample, part_name, T)
        after = depth_agreement(caster, snap.T_cam_part, sample.K, sample.depth_m, dist_observed_mm=dist) \
            if snap.kept else before
        move = mssd_mm(part, snap.T_cam_part, T) if snap.kept else 0.0
        disagreement = 0.0 if before.agreement is None else 1.0 - before.agreement
        suspicion = max(move / d_mm / MOVE_FLAG_D, disagreement / DISAGREE_FLAG)
        out.append(LabelCheck(sample.id, sample.step, part_name, _role(kit, sample.step, part_name), round(suspicion, 4),
                              suspicion >= 1.0, round(move, 3), round(move / d_mm, 5), before.agreement,
                              after.agreement, before.residual_mm, after.residual_mm, before.visib_fract, snap.points,
                              snap.note))
    return out


def check_labels(dataset, limit: int | None = None, progress: bool = False,
                 jobs: int = 1) -> tuple[list[LabelCheck], list[str]]:
    """(every pose checked, worst first; the samples that could not be read, one line each).
    ``jobs`` > 1: that many forked processes, each with its own Snapper, a few samples at a time
    (the same rows: a snap depends on its sample alone)."""
    from tqdm import tqdm

    from pvra_viz.datasets.check import pick_keys

    keys = list(pick_keys(dataset, limit))
    rows, errors = [], []
    bar = tqdm(total=len(keys), desc="check-labels", unit="sample", disable=not progress, leave=False)
    try:
        for chunk_rows, chunk_errors, n in _checked_chunks(dataset, keys, jobs):
            rows += chunk_rows
            errors += chunk_errors
            bar.update(n)
    finally:
        bar.close()
    rows.sort(key=lambda r: (-r.suspicion, r.sample_id, r.part))
    return rows, errors


class CheckLabelsError(RuntimeError):
    """The check could not finish (a worker process stopped); said in one line."""


CHUNK = 4  # samples a job checks at a time, at most: the bar moves and the jobs stay balanced to the end


def _checked_chunks(dataset, keys: list, jobs: int):
    """(rows, errors, samples) of each chunk of ``keys``, in the processes ``jobs`` asks for."""
    size = max(1, min(CHUNK, len(keys) // (4 * jobs)))  # small sets: one sample at a time, balanced
    chunks = [keys[i:i + size] for i in range(0, len(keys), size)]
    if jobs <= 1 or len(chunks) <= 1:
        snapper, casters = Snapper(), {}
        for chunk in chunks:
            yield _check_chunk(chunk, dataset, snapper, casters)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # Forked, the jobs start at once with this process's dataset and modules; each makes its own
    # Snapper (its model caches), so nothing is shared while they work.
    with ProcessPoolExecutor(min(jobs, len(chunks)), mp_context=multiprocessing.get_context("fork"),
                             initializer=_forked_init, initargs=(dataset,)) as pool:
        try:
            yield from pool.map(_check_in_worker, chunks)
        except BrokenProcessPool as e:  # a job killed (out of memory) or unable to start
            raise CheckLabelsError(f"a process of --jobs {jobs} stopped: {e}; run with --jobs 1 to see why") from None


_WORKER: dict = {}  # a job's dataset, Snapper and model casters


def _forked_init(dataset) -> None:
    _WORKER.update(dataset=dataset, snapper=Snapper(), casters={})


def _check_in_worker(keys: list) -> tuple[list[LabelCheck], list[str], int]:
    return _check_chunk(keys, _WORKER["dataset"], _WORKER["snapper"], _WORKER["casters"])


def _check_chunk(keys: list, dataset, snapper: Snapper, casters: dict) -> tuple[list[LabelCheck], list[str], int]:
    rows, errors = [], []
    for step, index in keys:
        try:
            sample = dataset.sample(step, index)
        except SampleError as e:
            errors.append(str(e))
            continue
        rows += check_sample(sample, snapper, casters)
    return rows, errors, len(keys)


def labels_csv(rows: list[LabelCheck]) -> str:
    """labels.csv: a header, then one row per pose, worst first (text cells spreadsheet-safe)."""
    from pvra_viz.triage import spreadsheet_safe

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        values = asdict(row)
        writer.writerow(["" if values[c] is None else spreadsheet_safe(values[c]) if isinstance(values[c], str)
                         else (f"{values[c]:.4f}" if isinstance(values[c], float) else values[c]) for c in COLUMNS])
    return buf.getvalue()


class LabelsError(ValueError):
    """labels.csv cannot be read: the message names the file, the line and the column."""


_NEEDED = ("sample_id", "part", "suspicion", "flagged")


def read_labels_csv(path) -> list[LabelCheck]:
    """labels.csv as check-labels wrote it (columns beyond those it knows are ignored, missing
    optional ones are empty), in its order. Raises LabelsError naming the line and the column."""
    from pathlib import Path

    from pvra_viz.triage import FORMULA_STARTS

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LabelsError(f"{path}: cannot read: {e}") from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    missing = [c for c in _NEEDED if header is None or c not in header]
    if missing:
        raise LabelsError(f"{path}: line 1: no column {', '.join(repr(c) for c in missing)} (expected the "
                          "labels.csv that pvra-viz check-labels writes)")
    at = {c: header.index(c) for c in COLUMNS if c in header}
    types = {name: f.type for name, f in LabelCheck.__dataclass_fields__.items()}
    out = []
    for line, cells in enumerate(reader, start=2):
        if not cells:
            continue
        values = {}
        for name in COLUMNS:
            cell = cells[at[name]] if name in at and at[name] < len(cells) else ""
            kind = types[name]
            try:
                if kind == "str":
                    values[name] = cell[1:] if cell.startswith("'") and cell[1:].startswith(FORMULA_STARTS) \
                        else cell  # spreadsheet_safe's quote taken off
                elif kind == "bool":
                    if cell not in ("True", "False"):
                        raise ValueError("expected True or False")
                    values[name] = cell == "True"
                elif kind == "int":
                    values[name] = int(cell) if cell else 0
                elif kind == "float":
                    values[name] = float(cell) if cell else 0.0
                else:  # float | None
                    values[name] = float(cell) if cell else None
            except ValueError:
                raise LabelsError(f"{path}: line {line}: column {name!r}: {cell[:40]!r} is not "
                                  f"{'True or False' if kind == 'bool' else 'a number'}") from None
        out.append(LabelCheck(**values))
    return out
