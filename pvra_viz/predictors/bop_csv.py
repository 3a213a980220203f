"""The BOP results CSV: how other pose estimators (FoundationPose, etc.) exchange their poses.

Header ``scene_id,im_id,obj_id,score,R,t,time``; one row per object estimate; ``R`` is 9
space-separated floats (row-major), ``t`` 3 floats in mm, ``time`` seconds per image or -1.

Import, per sample: the target's row gives ``T_cam_target``; the base's row gives ``T_cam_base``,
and the assembled pose is ``T_cam_base @ kit.T_base_target(target)``, exactly as the paper
derives the baselines' assembly poses. Several rows for one object of one image: the highest
score wins (the first of equal scores). Rows of the step's other parts are ignored.

Sample ids: ``scene_id`` is the assembly step and ``im_id`` the sample's number in its file names,
for both layouts (6DAPose ``stage_<scene_id>/<im_id>``; BOP ``<scene_id:06d>/<im_id:06d>``, its own
ids). ``obj_id``: the part's ``obj_id`` in the kit, else 1 + its index in the kit's order (the ids
the BOP layout uses, :func:`pvra_viz.datasets.bop.bop_obj_ids`).

Every bad file raises :class:`BopCsvError` naming the file and line, except for a NaN or inf in
a well-formed row: that row's sample is a failure saying which line and column (``NON_FINITE``),
and the rest of the file is scored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from pvra_viz import geometry
from pvra_viz.io import atomic_write_text
from pvra_viz.predictors import Prediction
from pvra_viz.predictors.records import NON_FINITE  # the words of such a failure, which the report lists

BOP_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
ROTATION_TOLERANCE = 1e-4  # max |R^T R - I|; BOP files print about 7 significant digits


class BopCsvError(ValueError):
    """A BOP results CSV that cannot be used; the message names the file and line."""


@dataclass(frozen=True)
class BopRow:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray | None  # 4x4, metres; None when the row holds a non-finite number
    time_s: float | None  # None for -1 (unknown)
    line: int
    problem: str | None = None  # why this row cannot be used (a NaN or inf): its sample's failure




class _NonFinite(ValueError):
    """A well-formed number that is NaN or inf: that row's sample fails, the file is still read."""


def _int(text: str, where: str, column: str) -> int:
    try:
        value = int(text.strip())
    except ValueError:
        raise BopCsvError(f"{where}: column '{column}' must be an integer, got {text.strip()!r}") from None
    if value < 0:
        raise BopCsvError(f"{where}: column '{column}' must be >= 0, got {value}")
    return value


def _floats(text: str, n: int, where: str, column: str) -> np.ndarray:
    parts = text.split()
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        values = None
    if values is None or len(parts) != n:
        raise BopCsvError(f"{where}: column '{column}' must be {n} space-separated finite numbers, got {text.strip()!r}")
    if not np.all(np.isfinite(values)):
        raise _NonFinite(f"{NON_FINITE} in column '{column}' ({text.strip()[:60]!r})")
    return values


def read_bop_csv(path: str | Path) -> list[BopRow]:
    """Parse and check every row (the header must name BOP's seven columns, in any order)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BopCsvError(f"{path}: no such BOP results file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BopCsvError(f"{path}: cannot read: {e}") from None
    lines = text.splitlines()
    header_at = next((i for i, line in enumerate(lines) if line.strip()), None)
    if header_at is None:
        raise BopCsvError(f"{path}: empty file (expected the header {','.join(BOP_HEADER)})")
    header = [h.strip() for h in lines[header_at].split(",")]
    if sorted(header) != sorted(BOP_HEADER):
        raise BopCsvError(f"{path}: line {header_at + 1}: header must be {','.join(BOP_HEADER)} "
                          f"(a BOP results CSV), got {lines[header_at].strip()!r}")
    col = {name: header.index(name) for name in BOP_HEADER}
    rows = []
    for i in range(header_at + 1, len(lines)):
        line = lines[i]
        if not line.strip():
            continue
        where = f"{path}: line {i + 1}"
        cells = line.split(",")
        if len(cells) != len(BOP_HEADER):
            raise BopCsvError(f"{where}: expected {len(BOP_HEADER)} comma-separated fields "
                              f"({','.join(header)}), got {len(cells)}")
        ids = dict(scene_id=_int(cells[col["scene_id"]], where, "scene_id"),
                   im_id=_int(cells[col["im_id"]], where, "im_id"), obj_id=_int(cells[col["obj_id"]], where, "obj_id"))
        problems = []
        values = {}
        for column, n in (("R", 9), ("t", 3), ("score", 1), ("time", 1)):
            try:
                values[column] = _floats(cells[col[column]], n, where, column)
            except _NonFinite as e:
                problems.append(str(e))
        if problems:  # that sample's failure (see prediction_from_rows); the rest of the file is scored
            rows.append(BopRow(**ids, score=-math.inf, T_cam_obj=None, time_s=None, line=i + 1,
                               problem=f"{path.name}: line {i + 1}: " + "; ".join(problems)))
            continue
        R = values["R"].reshape(3, 3)
        err = geometry.rotation_error(R)
        if err > ROTATION_TOLERANCE:
            detail = "its determinant is not +1" if math.isinf(err) else f"max |R^T R - I| = {err:.3g}"
            raise BopCsvError(f"{where}: column 'R' is not a rotation matrix (orthonormal, det +1): {detail}")
        time = values["time"][0]
        rows.append(BopRow(**ids, score=float(values["score"][0]), T_cam_obj=geometry.make_T(R, values["t"] / 1000.0),
                           time_s=None if time < 0 else float(time), line=i + 1))
    return rows


def sample_id_of(dataset, scene_id: int, im_id: int) -> str:
    """The dataset's id of BOP (scene_id, im_id): scene = step, im = the sample's number."""
    return dataset.ID_FORMAT.format(step=scene_id, name=im_id)


def bop_ids_of(dataset, sample_id: str) -> tuple[int, int]:
    """(scene_id, im_id) of a sample id of the dataset (KeyError if it has no such sample)."""
    step, index = dataset.locate(sample_id)
    return step, dataset.name(step, index)


def _obj_ids(kit) -> dict[str, int]:
    from pvra_viz.datasets.bop import bop_obj_ids

    return bop_obj_ids(kit)


def check_rows(path: str | Path, rows: list[BopRow], dataset) -> None:
    """Raise BopCsvError for a row whose image is not a sample of the dataset, or whose obj_id no
    part of the kit has."""
    part_of_id = {oid: name for name, oid in _obj_ids(dataset.kit).items()}
    for row in rows:
        where = f"{path}: line {row.line}"
        sample_id = sample_id_of(dataset, row.scene_id, row.im_id)
        try:
            dataset.locate(sample_id)
        except KeyError:
            raise BopCsvError(f"{where}: scene_id {row.scene_id}, im_id {row.im_id} is not a sample of "
                              f"{dataset.location} (no sample {sample_id!r}; scene_id is the assembly step, "
                              f"im_id the sample's number)") from None
        if row.obj_id not in part_of_id:
            known = ", ".join(f"{oid} ({name})" for oid, name in sorted(part_of_id.items()))
            raise BopCsvError(f"{where}: obj_id {row.obj_id} is not a part of kit '{dataset.kit.name}' "
                              f"(its obj ids: {known})")


def rows_by_image(rows: Iterable[BopRow]) -> dict[tuple[int, int], list[BopRow]]:
    """The rows of each (scene_id, im_id), in file order."""
    out: dict[tuple[int, int], list[BopRow]] = {}
    for row in rows:
        out.setdefault((row.scene_id, row.im_id), []).append(row)
    return out


def prediction_from_rows(rows: list[BopRow], sample_id: str, step: int, kit, method: str,
                         source: str = "BOP CSV") -> Prediction:
    """The Prediction of one sample from the rows of its image: the highest-scoring row of the
    target gives T_cam_target, that of the base T_cam_base and so T_cam_assembled."""
    ids = _obj_ids(kit)
    st = kit.step(step)
    unusable = [r.problem for r in rows if r.problem and r.obj_id in (ids[st.target], ids[st.base])]
    if unusable:
        return Prediction(sample_id=sample_id, method=method, T_cam_target=None, T_cam_assembled=None,
                          failure="; ".join(unusable), info={"source": source, "lines": [r.line for r in rows if r.problem]})
    best: dict[int, BopRow] = {}
    for row in rows:
        if row.problem:  # a row of a part this step does not score
            continue
        if row.obj_id not in best or row.score > best[row.obj_id].score:
            best[row.obj_id] = row
    target_row, base_row = best.get(ids[st.target]), best.get(ids[st.base])
    T_cam_target = None if target_row is None else target_row.T_cam_obj
    T_cam_base = None if base_row is None else base_row.T_cam_obj
    T_cam_assembled = None if T_cam_base is None else T_cam_base @ kit.T_base_target(st.target)
    missing = [] if target_row is not None else [f"no row for the target {st.target} (obj_id {ids[st.target]})"]
    if base_row is None:
        missing.append(f"no row for the base {st.base} (obj_id {ids[st.base]})")
    used = [r for r in (target_row, base_row) if r is not None]
    times = [r.time_s for r in used if r.time_s is not None]
    return Prediction(
        sample_id=sample_id, method=method, T_cam_target=T_cam_target, T_cam_assembled=T_cam_assembled,
        T_cam_base=T_cam_base, time_s=max(times) if times else None,
        failure=f"{source}: {'; '.join(missing)}" if missing else None,
        info={"source": source, "lines": [r.line for r in used], "scores": [r.score for r in used]})


def predictions_from_bop_csv(path: str | Path, dataset, method: str) -> dict[str, Prediction]:
    """One Prediction per sample the file has rows for, keyed by sample id.

    Raises BopCsvError for a bad row, an image that is not a sample of the dataset, or an obj_id
    that no part of the kit has. A sample whose target (or base) row is missing gets no target
    (or assembled) pose and says so in ``failure``.
    """
    path = Path(path)
    rows = read_bop_csv(path)
    check_rows(path, rows, dataset)
    out = {}
    for (scene_id, im_id), image_rows in rows_by_image(rows).items():
        sample_id = sample_id_of(dataset, scene_id, im_id)
        out[sample_id] = prediction_from_rows(image_rows, sample_id, scene_id, dataset.kit, method, path.name)
    return out


def _fmt(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)  # shortest text that reads back to the same float


def write_bop_csv(path: str | Path, predictions: Iterable[Prediction], dataset) -> Path:
    """Export predictions to a BOP results CSV (atomic write).

    Per sample: a target row from ``T_cam_target`` and a base row from ``T_cam_base``; a
    prediction with an assembled pose but no base pose gets the base pose that gives it,
    ``T_cam_assembled @ inv(T_base_target)``, so importing the file gives the same poses back.
    Score is ``info["score"]`` where given, else 1; time is ``time_s`` or -1.
    """
    kit = dataset.kit
    ids = _obj_ids(kit)
    lines = [",".join(BOP_HEADER)]
    for p in predictions:
        scene_id, im_id = bop_ids_of(dataset, p.sample_id)
        st = kit.step(scene_id)
        T_cam_base = p.T_cam_base
        if T_cam_base is None and p.T_cam_assembled is not None:
            T_cam_base = p.T_cam_assembled @ geometry.invert_T(kit.T_base_target(st.target))
        score = p.info.get("score", 1.0) if isinstance(p.info, dict) else 1.0
        time = -1.0 if p.time_s is None else float(p.time_s)
        for part, T in ((st.target, p.T_cam_target), (st.base, T_cam_base)):
            if T is None:
                continue
            R, t_mm = geometry.T_to_bop(T)
            lines.append(f"{scene_id},{im_id},{ids[part]},{float(score)!r},{_fmt(R)},{_fmt(t_mm)},{time!r}")
    path = Path(path)
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
