"""Checking that a dataset's frames line up: depth, intrinsics, poses and meshes.

For each part seen in a sample, its pixels are back-projected with the depth and K, moved into the
part's own frame with the ground-truth pose (``inv(T_cam_part)``) and measured against the part's
mesh (exact point-to-triangle distance, open3d's ``RaycastingScene.compute_distance``). With right
frames the distance is the depth noise (~0 on clean renders, ~1 mm with sensor noise); a frame
mix-up (optical vs body frame, mm vs m, a transposed rotation) gives tens of mm.

Pixels on a label boundary are left out (``erode``): the depth there can belong to either side.
"""

from __future__ import annotations

import math
import weakref

import cv2
import numpy as np

from pvra_viz import geometry
from pvra_viz.datasets.sample import Sample, SampleError, backproject
from pvra_viz.kits.spec import Part

# Log-spaced histogram of per-pixel errors (mm): exact means from sums, p95 to ~1 % from bins.
_EDGES_MM = np.concatenate([[0.0], np.geomspace(1e-4, 1e5, 1601)])
_N_BINS = len(_EDGES_MM)  # the last bin holds everything beyond 1e5 mm

_SCENES: "weakref.WeakKeyDictionary[Part, object]" = weakref.WeakKeyDictionary()


def _distance_scene(part: Part):
    scene = _SCENES.get(part)
    if scene is None:
        scene = _make_scene(part)
        _SCENES[part] = scene
    return scene


def _make_scene(part: Part):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(part.mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(part.mesh.faces, np.uint32)))
    return scene


def part_pixels(sample: Sample, part: str, erode: int = 1) -> np.ndarray:
    """Flat indices of the pixels of ``part`` that have a depth, ``erode`` pixels away from its outline."""
    mask = sample.mask(part)
    if erode > 0 and mask.any():
        k = np.ones((2 * erode + 1, 2 * erode + 1), np.uint8)
        mask = cv2.erode(mask.view(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return np.flatnonzero(mask.reshape(-1) & (sample.depth_m.reshape(-1) > 0))


def _distances(sample: Sample, part: str, idx: np.ndarray, T_cam_part: np.ndarray, depth_factor: float = 1.0) -> np.ndarray:
    import open3d as o3d

    if idx.size == 0:
        return np.zeros(0, np.float64)
    W = sample.width
    v, u = np.divmod(idx, W)
    z = sample.depth_m.reshape(-1)[idx] * np.float32(depth_factor)
    p_cam = backproject(sample.K, u, v, z).astype(np.float64)
    p_part = geometry.transform_points(geometry.invert_T(T_cam_part), p_cam).astype(np.float32)
    d = _distance_scene(sample.kit.parts[part]).compute_distance(o3d.core.Tensor(p_part)).numpy()
    return d.astype(np.float64)


def reprojection_errors_m(sample: Sample, part: str, erode: int = 1, max_pixels: int | None = None) -> np.ndarray:
    """Per visible pixel of ``part``: distance (m) of its back-projected point, moved into the part
    frame with the ground-truth pose, to the part's mesh. Empty if the part is not visible (or has
    no pose in the sample). ``max_pixels`` takes an evenly strided subset (the viewer's quick look)."""
    if part not in sample.T_cam_part:
        return np.zeros(0, np.float64)
    idx = part_pixels(sample, part, erode)
    if max_pixels is not None and idx.size > max_pixels:
        idx = idx[:: -(-idx.size // max_pixels)]
    return _distances(sample, part, idx, sample.T_cam_part[part])


# Frame mix-ups to test when a part is off: name -> (T_cam_part -> corrected T, depth factor)
_ROS_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _alternatives(sample: Sample | None = None):
    R_bo = geometry.make_T(_ROS_R_BODY_OPTICAL, np.zeros(3))
    R_ob = geometry.invert_T(R_bo)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])

    def transposed(T):
        return geometry.make_T(T[:3, :3].T, T[:3, 3])

    def scaled(f):
        return lambda T: geometry.make_T(T[:3, :3], T[:3, 3] * f)

    exact = []
    T_world_body = None if sample is None else sample.extras.get("T_world_body")
    if T_world_body is not None and sample.T_world_cam is not None:
        T_body_cam = geometry.invert_T(T_world_body) @ sample.T_world_cam
        T_cam_body = geometry.invert_T(T_body_cam)
        exact = [("the poses are in the camera body frame (base_link), not the depth optical frame",
                  lambda T: T_cam_body @ T, 1.0),
                 ("the optical and body frames are swapped (dptopt_cam_*_w2c and cam_*_w2c exchanged, "
                  "or optical-frame poses stored where body-frame poses belong)", lambda T: T_body_cam @ T, 1.0)]
    return exact + [
        ("the rotation is transposed (R stored column-major, or the inverse pose)", transposed, 1.0),
        ("the pose is inverted (T_part_cam given where T_cam_part belongs)", geometry.invert_T, 1.0),
        ("the pose is in the camera body frame (x forward, ROS), not the optical frame", lambda T: R_ob @ T, 1.0),
        ("the pose is in the optical frame where the camera body frame was expected", lambda T: R_bo @ T, 1.0),
        ("the pose is in an OpenGL camera frame (y up, z backwards), not OpenCV's", lambda T: flip @ T, 1.0),
        ("the translation is 1000x too large (mm read as m)", scaled(1e-3), 1.0),
        ("the translation is 1000x too small (m read as mm)", scaled(1e3), 1.0),
        ("the depth is 1000x too large (depth_scale: mm read as m)", lambda T: T, 1e-3),
        ("the depth is 1000x too small (depth_scale: m read as mm)", lambda T: T, 1e3),
        ("the depth scale is off by 10x (BOP depth_scale 0.1 ignored?)", lambda T: T, 0.1),
        ("the depth scale is off by 10x the other way", lambda T: T, 10.0),
    ]


def diagnose(sample: Sample, part: str, erode: int = 1) -> str | None:
    """Which common frame mix-up, undone, makes ``part`` line up in ``sample`` (None if none does)."""
    if part not in sample.T_cam_part:
        return None
    idx = part_pixels(sample, part, erode)
    if idx.size == 0:
        return None
    if idx.size > 4000:
        idx = idx[np.random.default_rng(0).choice(idx.size, 4000, replace=False)]
    base = float(np.mean(_distances(sample, part, idx, sample.T_cam_part[part])))
    best = None
    for text, fix, depth_factor in _alternatives(sample):
        m = float(np.mean(_distances(sample, part, idx, fix(sample.T_cam_part[part]), depth_factor)))
        if m < 0.2 * base and (best is None or m < best[1]):
            best = (text, m)
    if best is None:
        return None
    return f"{best[0]}: undoing it brings the mean error from {base * 1000:.1f} mm to {best[1] * 1000:.2f} mm"


class _Acc:
    """Running mean and histogram of errors (mm)."""

    __slots__ = ("n", "sum", "hist", "samples")

    def __init__(self):
        self.n = 0
        self.sum = 0.0
        self.hist = np.zeros(_N_BINS, np.int64)
        self.samples = 0

    def add(self, err_mm: np.ndarray) -> None:
        if err_mm.size == 0:
            return
        self.n += int(err_mm.size)
        self.sum += float(err_mm.sum())
        b = np.searchsorted(_EDGES_MM, err_mm, side="right") - 1
        self.hist += np.bincount(np.clip(b, 0, _N_BINS - 1), minlength=_N_BINS)
        self.samples += 1

    def merge(self, other: "_Acc") -> None:
        self.n += other.n
        self.sum += other.sum
        self.hist += other.hist
        self.samples += other.samples

    @property
    def mean(self) -> float | None:
        return self.sum / self.n if self.n else None

    def quantile(self, q: float) -> float | None:
        if not self.n:
            return None
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, q * self.n))
        i = min(i, _N_BINS - 1)
        hi = _EDGES_MM[i + 1] if i + 1 < len(_EDGES_MM) else _EDGES_MM[-1]
        lo = _EDGES_MM[i]
        return float(math.sqrt(lo * hi)) if lo > 0 else float(hi)

    def summary(self) -> dict:
        return {"pixels": self.n, "samples": self.samples, "mean_mm": _r(self.mean), "p95_mm": _r(self.quantile(0.95))}


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(float(x), nd)


def pick_keys(dataset, limit: int | None, keys: list[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """Every (step, index) (of ``keys``, default the dataset's), or ``limit`` of them spread evenly
    (every step represented)."""
    keys = list(dataset.keys()) if keys is None else list(keys)
    if limit is None or limit >= len(keys):
        return keys
    if limit <= 0:
        return []
    pos = np.unique(np.linspace(0, len(keys) - 1, limit).round().astype(int))
    return [keys[i] for i in pos]


def check_dataset(dataset, limit: int | None = None, progress: bool = True, threshold_mm: float = 1.0,
                  erode: int = 1, max_errors: int = 20) -> dict:
    """Check every sample (or ``limit`` of them, spread over the dataset).

    Returns the summary ``{"samples", "failed", "empty_target", "reproj_mean_mm", "reproj_p95_mm"}``
    plus details: ``steps`` (per step: counts and per-part pixels / mean / p95), ``parts_off``
    (step, part and mean of every part whose mean error is >= ``threshold_mm``), ``errors`` (the
    first ``max_errors`` load failures, id and message), ``hints`` (frame mix-ups that would explain
    the parts off), ``ok`` and ``problems`` (why not ok, one line each).
    """
    from tqdm import tqdm

    keys = pick_keys(dataset, limit)
    kit = dataset.kit
    total = _Acc()
    per: dict[tuple[int, str], _Acc] = {}
    steps: dict[int, dict] = {s: {"samples": 0, "failed": 0, "empty_target": 0, "target": kit.step(s).target,
                                  "base": kit.step(s).base} for s in dataset.steps}
    errors: list[dict] = []
    failed = empty = 0
    worst: dict[tuple[int, str], tuple[float, int]] = {}  # (step, part) -> (mean error of its worst sample, index)
    unposed = 0
    for step, index in tqdm(keys, desc="check-data", unit="sample", disable=not progress, leave=False):
        st = steps[step]
        st["samples"] += 1
        try:
            sample = dataset.sample(step, index)
        except SampleError as e:
            failed += 1
            st["failed"] += 1
            if len(errors) < max_errors:
                errors.append({"id": _gid(dataset, step, index), "error": str(e)})
            continue
        target_label = sample.part_label(sample.target)
        if not np.any((sample.labels == target_label) & (sample.depth_m > 0)):
            empty += 1
            st["empty_target"] += 1
        present = np.unique(sample.labels)
        for lab in present[present > 0]:
            part = kit.order[int(lab) - 1]
            if part not in sample.T_cam_part:
                unposed += 1
                continue
            err_mm = reprojection_errors_m(sample, part, erode) * 1000.0
            if err_mm.size == 0:
                continue
            acc = per.setdefault((step, part), _Acc())
            acc.add(err_mm)
            total.add(err_mm)
            m = float(err_mm.mean())
            if m > worst.get((step, part), (-1.0, 0))[0]:
                worst[(step, part)] = (m, index)

    for (step, part), acc in sorted(per.items(), key=lambda kv: (kv[0][0], kit.order.index(kv[0][1]))):
        steps[step].setdefault("parts", {})[part] = acc.summary()
    for step, st in steps.items():
        acc = _Acc()
        for (s, _), a in per.items():
            if s == step:
                acc.merge(a)
        st["mean_mm"], st["p95_mm"] = _r(acc.mean), _r(acc.quantile(0.95))
        st.setdefault("parts", {})

    parts_off = []
    for (step, part), acc in per.items():
        if acc.mean is not None and acc.mean >= threshold_mm:
            role = "target" if part == kit.step(step).target else "base" if part == kit.step(step).base else "other"
            parts_off.append({"step": step, "part": part, "role": role, "mean_mm": _r(acc.mean), "p95_mm": _r(acc.quantile(0.95)),
                              "worst_id": _gid(dataset, step, worst[(step, part)][1])})
    parts_off.sort(key=lambda d: -(d["mean_mm"] or 0))
    hints: list[dict] = []
    for off in parts_off[:3]:
        step, index = off["step"], worst[(off["step"], off["part"])][1]
        try:
            hint = diagnose(dataset.sample(step, index), off["part"], erode)
        except SampleError:
            hint = None
        if hint and not any(h["hint"].split(":")[0] == hint.split(":")[0] for h in hints):
            hints.append({"step": step, "part": off["part"], "id": off["worst_id"], "hint": hint})

    summary = {"samples": len(keys), "failed": failed, "empty_target": empty,
               "reproj_mean_mm": _r(total.mean), "reproj_p95_mm": _r(total.quantile(0.95))}
    problems = []
    if not keys:
        problems.append("the dataset has no samples")
    if failed:
        problems.append(f"{failed} of {len(keys)} samples failed to load")
    if total.mean is None and keys and failed < len(keys):
        problems.append("no part pixel with a depth was found in any sample: nothing could be checked")
    elif total.mean is not None and total.mean >= threshold_mm:
        worst_txt = ", ".join(f"step {o['step']} {o['part']} ({o['role']}) {o['mean_mm']:.1f} mm" for o in parts_off[:5])
        problems.append(f"reproj_mean_mm {total.mean:.2f} >= {threshold_mm:g}: the frames do not line up; "
                        f"parts off: {worst_txt}")
    for h in hints:
        problems.append(f"step {h['step']} {h['part']} (e.g. {h['id']}): {h['hint']}")
    return {**summary, "steps": steps, "parts_off": parts_off, "errors": errors, "hints": hints,
            "labelled_without_pose": unposed, "ok": not problems, "problems": problems, "threshold_mm": threshold_mm}


def _gid(dataset, step: int, index: int) -> str:
    try:
        return dataset.global_id(step, index)
    except Exception:  # noqa: BLE001 - only for messages
        return f"step {step} index {index}"


def format_report(result: dict, kit) -> list[str]:
    """Human-readable lines: per step the counts and each part's error, parts off flagged."""
    lines = []
    thr = result.get("threshold_mm", 1.0)
    for step, st in sorted(result["steps"].items()):
        lines.append(f"step {step} (target {st['target']}, base {st['base']}): {st['samples']} samples, "
                     f"{st['failed']} failed, {st['empty_target']} with an empty target"
                     + (f", mean {st['mean_mm']:.3f} mm, p95 {st['p95_mm']:.3f} mm" if st.get("mean_mm") is not None else ""))
        for part, p in st["parts"].items():
            flag = "  <-- OFF" if p["mean_mm"] is not None and p["mean_mm"] >= thr else ""
            lines.append(f"    {part:<16} mean {p['mean_mm']:9.3f} mm   p95 {p['p95_mm']:9.3f} mm   "
                         f"{p['pixels']:>9} px in {p['samples']} samples{flag}")
    for e in result["errors"]:
        lines.append(f"failed: {e['id']}: {e['error']}")
    if result["failed"] > len(result["errors"]):
        lines.append(f"... and {result['failed'] - len(result['errors'])} more failed samples")
    return lines
