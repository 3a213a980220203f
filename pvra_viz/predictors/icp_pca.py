"""CAD-ICP-PCA, the paper's registration baseline, as a :class:`~pvra_viz.predictors.Predictor`.

For the target and for the base separately: take the 3D points of the part's mask, initialise the
pose from the mask's centroid and principal axes, refine it by ICP against points sampled on the
part's CAD model, and derive the assembled pose from the kit,
``T_cam_assembled = T_cam_base_est @ kit.T_base_target(target)``, exactly as the paper derives the
baselines' assembly poses.

Masks (the method's name says which):

- ``icp-gt``: the dataset's labels (dense silhouettes, every pixel with a depth). This variant
  reads the labels and nothing else of the ground truth (never a pose).
- ``icp-<method>``: the roles another predictor gave its own sampled points (sparse), e.g. PVRA's
  segmentation; any object with ``name`` and ``predict(sample)`` (or its Prediction, given to
  :meth:`IcpPcaPredictor.predict_with_masks`).

Why the details below (the plain recipe fails often on these parts):

- The camera sees one side of a part, so the mask's centroid lies in front of the model's centre
  and its principal axes are those of a partial surface. The translation is initialised from the
  centroid of the model points that face the camera under each rotation hypothesis, and every
  sign / axis-order ambiguity of PCA is tried (24 proper rotations; for a model with two similar
  principal extents, e.g. a round part, also rotations about its distinct axis and copies tilted
  by ``tilt_deg``), less the hypotheses that a declared symmetry of the part makes equal
  (:mod:`~pvra_viz.predictors.pca_hypotheses`).
- ICP runs scene -> model (every observed point has a counterpart on the model, while most model
  points are unseen), point-to-plane on the model's exact face normals, with a Tukey kernel
  against mask bleed and flying pixels, coarse to fine in the correspondence distance: every
  hypothesis first in a vectorised ranking ICP (numpy, a voxel grid for the nearest model point,
  the worse half dropped after each round), then the best ``keep`` with open3d's
  ``registration_icp``, the winner last on all its registered points
  (:mod:`~pvra_viz.predictors.batched_icp`).
- Hypotheses are scored robustly: the truncated distance of the observed points to the model plus
  the fraction of the model's camera-facing points that the depth image sees *through* (free
  space in front of the measured surface). Occluded model points (behind the measured surface)
  cost nothing, so occlusion by other parts does not count against the right pose
  (:mod:`~pvra_viz.predictors.pose_score`).

This module combines them: :class:`IcpPcaPredictor`, the per-part model sample that all three
read (:func:`build_model_sample`), the masks, and the ``--pred icp-...`` methods.
Units: metres. Frames: ``T_a_b`` maps coordinates in frame b into frame a (``T_cam_part``: the
part frame into the camera's optical frame).

Deterministic: point subsets are drawn from a generator seeded by ``IcpSettings.seed`` alone.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from pvra_viz import geometry
from pvra_viz.open3d_threads import single_threaded
from pvra_viz.predictors import Prediction, failed
from pvra_viz.predictors.batched_icp import NearestGrid, batched_icp, invert_batch
from pvra_viz.predictors.icp_types import IcpSettings, ModelSample
from pvra_viz.predictors.method_types import DerivedMethod, Method, PredictorMethod
from pvra_viz.predictors.pca_hypotheses import initial_poses, principal_axes, rotation_factors, tilted
from pvra_viz.predictors.pose_score import FreeSpace, batched_scores
from pvra_viz.roles import ROLE_BASE, ROLE_NAMES, ROLE_TARGET

GT_MASKS = "gt"


@dataclass
class MaskPoints:
    """The points a method registers: flat pixel index, role and camera-frame xyz of each."""

    pixel: np.ndarray  # (N,) int64
    role: np.ndarray  # (N,) uint8
    xyz: np.ndarray  # (N, 3) float64, metres, optical frame


@dataclass
class PartFit:
    """The registration of one part: its pose, or why there is none."""

    T_cam_part: np.ndarray | None
    failure: str | None = None
    points: np.ndarray | None = None  # indices into the role's mask points that were registered
    info: dict = field(default_factory=dict)


def assembled_pose(kit, target: str, T_cam_base: np.ndarray) -> np.ndarray:
    """The target's assembled pose from an estimate of its base's pose (the paper's derivation)."""
    return T_cam_base @ kit.T_base_target(target)


class IcpPcaPredictor:
    """CAD-ICP-PCA with ground-truth masks (``masks="gt"``) or another method's predicted roles.

    ``masks``: ``"gt"``, or an object with ``name`` and ``predict(sample) -> Prediction`` whose
    ``pixel`` and ``role`` (and ``xyz`` when it has them) give the masks. ``name`` defaults to
    ``icp-gt`` / ``icp-<masks.name>``.
    """

    def __init__(self, masks="gt", settings: IcpSettings | None = None, name: str | None = None):
        if isinstance(masks, str):
            if masks != GT_MASKS:
                raise ValueError(f"masks must be 'gt' or a predictor with predict(sample), got {masks!r}")
        elif not callable(getattr(masks, "predict", None)):
            raise TypeError(f"masks must be 'gt' or a predictor with predict(sample), got {type(masks).__name__}")
        self.masks = masks
        self.settings = settings or IcpSettings()
        mask_name = GT_MASKS if isinstance(masks, str) else str(getattr(masks, "name", "masks"))
        self.name = name or f"icp-{mask_name}"
        self._models: dict[int, tuple[object, ModelSample]] = {}
        self._lock = threading.Lock()

    # -- Predictor -----------------------------------------------------------------------------

    def predict(self, sample) -> Prediction:
        """Register target and base; never raises for a bad sample (a failed Prediction says why).

        ``time_s`` is the registration's own time (masks included for ``gt``); the time another
        method took to give its masks is ``info["masks_time_s"]``."""
        t0 = time.perf_counter()
        if isinstance(self.masks, str):
            try:
                points = gt_mask_points(sample)
            except Exception as e:  # a broken sample must not take the caller down
                return self._failed(sample, f"cannot read the ground-truth masks: {type(e).__name__}: {e}", t0)
            return self._register_all(sample, points, t0, {"masks": GT_MASKS})
        try:
            mask_prediction = self.masks.predict(sample)
        except Exception as e:
            return self._failed(sample, f"masks from {self.masks.name!r} raised {type(e).__name__}: {e}", t0)
        if mask_prediction.time_s is None:
            mask_prediction.time_s = time.perf_counter() - t0
        return self.predict_with_masks(sample, mask_prediction)

    def predict_with_masks(self, sample, mask_prediction: Prediction) -> Prediction:
        """Register with the roles of an existing Prediction of another method (what ``evaluate``
        does with a method it runs for its own column anyway)."""
        t0 = time.perf_counter()
        source = mask_prediction.method
        info = {"masks": source, "masks_time_s": mask_prediction.time_s}
        if mask_prediction.role is None or mask_prediction.pixel is None:
            why = mask_prediction.failure or "it gave no roles"
            return self._failed(sample, f"no masks from {source!r}: {why}", t0, info=info)
        try:
            points = predicted_mask_points(sample, mask_prediction)
        except Exception as e:
            return self._failed(sample, f"cannot use the masks from {source!r}: {type(e).__name__}: {e}", t0,
                                info=info)
        return self._register_all(sample, points, t0, info)

    # -- the method ----------------------------------------------------------------------------

    def _failed(self, sample, reason: str, t0: float, **fields) -> Prediction:
        return failed(sample, self.name, reason, time_s=time.perf_counter() - t0, **fields)

    def _register_all(self, sample, points: MaskPoints, t0: float, info: dict) -> Prediction:
        try:
            kit, target, base = sample.kit, sample.target, sample.base
            fits = {}
            for role, part in ((ROLE_TARGET, target), (ROLE_BASE, base)):
                fits[role] = self.register(sample, part, points.xyz[points.role == role], role)
        except Exception as e:  # a bug or a broken mesh: one sample's failure, never the caller's
            return self._failed(sample, f"ICP-PCA error: {type(e).__name__}: {e}", t0)
        used = []
        for role, fit in fits.items():
            role_index = np.flatnonzero(points.role == role)
            info[ROLE_NAMES[role]] = fit.info
            if fit.points is not None:
                used.append(role_index[fit.points])
        used = np.sort(np.concatenate(used)) if used else np.zeros(0, np.int64)
        T_cam_target, T_cam_base = fits[ROLE_TARGET].T_cam_part, fits[ROLE_BASE].T_cam_part
        T_cam_assembled = assembled_pose(kit, target, T_cam_base) if T_cam_base is not None else None
        reasons = [fit.failure for fit in fits.values() if fit.failure]
        pred = Prediction(sample_id=sample.id, method=self.name, T_cam_target=T_cam_target,
                          T_cam_assembled=T_cam_assembled,
                          T_cam_base=T_cam_base, pixel=points.pixel[used], role=points.role[used],
                          xyz=points.xyz[used].astype(np.float32), failure="; ".join(reasons) or None, info=info)
        pred.time_s = time.perf_counter() - t0
        return pred

    def model(self, part) -> ModelSample:
        """The cached surface sample of a part's CAD model (built on first use)."""
        key = id(part)
        hit = self._models.get(key)
        if hit is not None and hit[0] is part:
            return hit[1]
        with self._lock:
            hit = self._models.get(key)
            if hit is None or hit[0] is not part:
                hit = self._models[key] = (part, build_model_sample(part, self.settings))
        return hit[1]

    def register(self, sample, part_name: str, xyz: np.ndarray, role: int = ROLE_TARGET) -> PartFit:
        """Pose of one part from its mask points (camera frame), or a failure saying why."""
        s = self.settings
        what = ROLE_NAMES.get(role, "part")
        n = len(xyz)
        if n < s.min_points:
            return PartFit(None, f"too few {what} points ({part_name}): {n} < {s.min_points}",
                           info={"n_points": int(n)})
        t0 = time.perf_counter()
        model = self.model(sample.kit.parts[part_name])
        d = model.diameter_m
        rng = np.random.default_rng([s.seed, role])
        fine_idx = np.sort(rng.choice(n, s.fine_points, replace=False)) if n > s.fine_points else np.arange(n)
        coarse_idx = fine_idx[np.sort(rng.choice(len(fine_idx), s.coarse_points, replace=False))] \
            if len(fine_idx) > s.coarse_points else fine_idx
        fine, coarse = xyz[fine_idx], xyz[coarse_idx]
        free_space = FreeSpace(sample.depth_m, sample.K, max(s.score_distance * d, s.min_distance_m))

        T_cam_model = initial_poses(fine, model)
        n_hypotheses = len(T_cam_model)
        # Ranking: a few ICP iterations of every hypothesis at once (vectorised; one open3d call
        # per hypothesis would cost more in call overhead than in arithmetic), then the score.
        # Successive halving: after each round only the better half goes on iterating.
        T_model_cam = invert_batch(T_cam_model)
        for r, iterations in enumerate(s.coarse_rounds):
            if r:
                order = np.argsort(scores, kind="stable")
                T_model_cam = T_model_cam[order[: max(s.keep, (len(order) + 1) // 2)]]
            level = s.coarse_distance[min(r, len(s.coarse_distance) - 1)]
            T_model_cam = batched_icp(coarse, model, T_model_cam, max(level * d, s.min_distance_m), iterations)
            scores = batched_scores(invert_batch(T_model_cam), coarse, model, free_space, s, exact=False)
        T_cam_model = invert_batch(T_model_cam)
        ranked = [(float(scores[i]), T_cam_model[i]) for i in np.argsort(scores, kind="stable")]
        coarse_pcd = _pcd(coarse)
        fine_pcd = _pcd(fine)
        t_rank = time.perf_counter() - t0
        # The best few are refined through the schedule on the ranking points, and the winner
        # once more at the finest distance on all the registered points (most of the ICP time
        # would go into refining losers at full resolution).
        best = None
        for _, T in ranked[: s.keep]:
            T = self._icp(coarse_pcd, model, T, s.schedule[:-1], s.iterations, s.converged)
            sc = self.score(T, fine, model, free_space)
            if best is None or sc < best[0]:
                best = (sc, T)
        T_cam_part = self._icp(fine_pcd, model, best[1], s.schedule[-1:], s.iterations, s.converged)
        score = self.score(T_cam_part, fine, model, free_space)
        dist = model.tree.query(geometry.transform_points(geometry.invert_T(T_cam_part), fine))[0]
        return PartFit(T_cam_part, points=fine_idx, info={
            "n_points": int(n), "n_registered": int(len(fine)), "hypotheses": n_hypotheses, "score": float(score),
            "median_distance_mm": float(np.median(dist) * 1000.0), "rank_s": t_rank,
            "total_s": time.perf_counter() - t0})

    def _icp(self, source_pcd, model: ModelSample, T_cam_model: np.ndarray, schedule, iterations: int,
             converged: float) -> np.ndarray:
        """ICP of the observed points (source, camera frame) onto the model (target, part frame);
        returns the refined T_cam_model."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        s = self.settings
        T_model_cam = geometry.invert_T(T_cam_model)
        for level in schedule:
            dist = max(level * model.diameter_m, s.min_distance_m)
            if model.pcd.has_normals():
                estimation = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
            else:
                estimation = reg.TransformationEstimationPointToPoint()
            # One thread: open3d's parallel sums change the pose's last bits from call to call.
            with single_threaded():
                result = reg.registration_icp(source_pcd, model.pcd, dist, T_model_cam, estimation,
                                              reg.ICPConvergenceCriteria(converged, converged, iterations))
            if len(result.correspondence_set) >= 3:
                T_model_cam = np.asarray(result.transformation)
        return geometry.invert_T(T_model_cam)

    def score(self, T_cam_model: np.ndarray, observed: np.ndarray, model: ModelSample,
              free_space: FreeSpace) -> float:
        """Lower is better (see :func:`batched_scores`)."""
        return float(batched_scores(T_cam_model[None], observed, model, free_space, self.settings)[0])


def _pcd(points: np.ndarray):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pcd


def build_model_sample(part, settings: IcpSettings) -> ModelSample:
    """Sample a part's CAD surface (area-weighted, seeded) with face normals, PCA and a KD-tree."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from pvra_viz.keypoints.fps import sample_surface

    mesh = part.mesh
    cand = sample_surface(mesh, settings.model_points, seed=settings.seed)
    normals = np.asarray(mesh.face_normals, float)[cand.faces]
    points = cand.points
    _, axes, var = principal_axes(points)
    distinct = None
    if var[1] > settings.similar_extent * var[0]:
        distinct = 2  # the two largest are alike: a disc or a squat round part
    elif var[2] > settings.similar_extent * var[1]:
        distinct = 0  # the two smallest are alike: a rod
    syms = [np.eye(3)] + [np.asarray(S, float)[:3, :3] for S in part.symmetries_discrete]
    cont = part.symmetries_continuous[0].axis if part.symmetries_continuous else None
    if cont is not None:
        # A declared axis of revolution is the distinct axis, whatever the sampled variances say
        # (a flat or a set-screw makes them unequal): it becomes a principal axis exactly.
        cont = np.asarray(cont, float) / np.linalg.norm(cont)
        distinct = int(np.argmax(np.abs(axes.T @ cont)))
        others = [k for k in range(3) if k != distinct]
        axes = axes.copy()
        axes[:, distinct] = cont
        u = axes[:, others[0]] - (axes[:, others[0]] @ cont) * cont
        axes[:, others[0]] = u / np.linalg.norm(u)
        axes[:, others[1]] = np.cross(axes[:, (others[1] + 1) % 3], axes[:, (others[1] + 2) % 3])
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    if np.all(np.isfinite(normals)) and len(normals):
        pcd.normals = o3d.utility.Vector3dVector(normals)
    syms = np.stack(syms)
    margin = max(max(settings.coarse_distance) * part.diameter_m, settings.min_distance_m)
    grid = NearestGrid(points, max(part.diameter_m / settings.grid_cells, 5e-4), margin)
    grid.normals32 = normals.astype(np.float32)
    factors = rotation_factors(axes, distinct, syms, cont, settings.yaw_steps)
    if distinct is not None and settings.tilt_deg > 0:
        factors = np.concatenate([factors, tilted(factors, axes, distinct, math.radians(settings.tilt_deg))])
    return ModelSample(points, normals, float(part.diameter_m), axes, var, distinct, syms, cont,
                       cKDTree(points), pcd, factors, grid)


def gt_mask_points(sample) -> MaskPoints:
    """Every pixel of the target's and the base's ground-truth masks that has a depth,
    back-projected (the -GT variant's masks: dense silhouettes)."""
    from pvra_viz.datasets.sample import backproject

    roles = sample.roles().reshape(-1)
    depth = np.asarray(sample.depth_m, np.float32)
    z = depth.reshape(-1)
    idx = np.flatnonzero((roles != 0) & (z > 0))
    v, u = np.divmod(idx, sample.width)
    xyz = backproject(sample.K, u, v, z[idx]).astype(np.float64)
    return MaskPoints(idx.astype(np.int64), roles[idx].astype(np.uint8), xyz)


def predicted_mask_points(sample, prediction: Prediction) -> MaskPoints:
    """The points another method labelled target or base, each pixel once, back-projected from
    the depth image (or the method's own xyz where it gave them)."""
    from pvra_viz.datasets.sample import backproject

    pixel = np.asarray(prediction.pixel, np.int64).reshape(-1)
    role = np.asarray(prediction.role).reshape(-1).astype(np.uint8)
    if len(pixel) != len(role):
        raise ValueError(f"{len(pixel)} pixel indices but {len(role)} roles")
    H, W = sample.height, sample.width
    if len(pixel) and (pixel.min() < 0 or pixel.max() >= H * W):
        raise ValueError(f"pixel indices outside the {W}x{H} image")
    _, first = np.unique(pixel, return_index=True)  # PVN3D-style sampling repeats pixels when short
    first = np.sort(first)
    keep = first[(role[first] == ROLE_TARGET) | (role[first] == ROLE_BASE)]
    pixel, role = pixel[keep], role[keep]
    if prediction.xyz is not None and len(prediction.xyz) == len(prediction.pixel):
        xyz = np.asarray(prediction.xyz, np.float64)[keep]
        good = np.all(np.isfinite(xyz), axis=1) & (xyz[:, 2] > 0)
    else:
        z = np.asarray(sample.depth_m, np.float32).reshape(-1)[pixel]
        v, u = np.divmod(pixel, W)
        xyz = backproject(sample.K, u, v, z).astype(np.float64)
        good = z > 0
    return MaskPoints(pixel[good], role[good], xyz[good])


# ---------------------------------------------------------------------------------------------
# ``--pred icp-gt`` / ``--pred icp-<method>`` (resolved in pvra_viz.predictors.methods)


def icp_method(name: str, spec: str, masks) -> Method:
    """The Method of ``--pred icp-gt`` (``masks="gt"``: the dataset's masks) or ``--pred
    icp-<method>[=VALUE]`` (``masks``: that method, already resolved by the registry, whose roles
    are registered)."""
    if isinstance(masks, str):
        return PredictorMethod(name, IcpPcaPredictor(GT_MASKS, name=name), spec=spec, kind="builtin",
                               source="CAD-ICP-PCA on the ground-truth masks")
    predictor = IcpPcaPredictor(masks, name=name)
    return DerivedMethod(name, spec, f"CAD-ICP-PCA on the roles of {masks.name} ({masks.source})",
                         masks, predictor.predict_with_masks, predictor)
