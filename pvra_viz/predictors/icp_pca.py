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
  by ``tilt_deg``), less the hypotheses that a declared symmetry of the part makes equal.
- ICP runs scene -> model (every observed point has a counterpart on the model, while most model
  points are unseen), point-to-plane on the model's exact face normals, with a Tukey kernel
  against mask bleed and flying pixels, coarse to fine in the correspondence distance: every
  hypothesis first in a vectorised ranking ICP (numpy, a voxel grid for the nearest model point,
  the worse half dropped after each round), then the best ``keep`` with open3d's
  ``registration_icp``, the winner last on all its registered points.
- Hypotheses are scored robustly: the truncated distance of the observed points to the model plus
  the fraction of the model's camera-facing points that the depth image sees *through* (free
  space in front of the measured surface). Occluded model points (behind the measured surface)
  cost nothing, so occlusion by other parts does not count against the right pose.

Deterministic: point subsets are drawn from a generator seeded by ``IcpSettings.seed`` alone.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from itertools import permutations, product

import numpy as np

from pvra_viz import geometry
from pvra_viz.predictors import Prediction, failed
from pvra_viz.roles import ROLE_BASE, ROLE_NAMES, ROLE_TARGET

GT_MASKS = "gt"


@dataclass(frozen=True)
class IcpSettings:
    """Knobs of CAD-ICP-PCA. Distances relative to the part's diameter ``d`` unless named ``_m``."""

    min_points: int = 30  # fewer mask points (with a depth) than this for a role: a failure, as the paper counts
    model_points: int = 2000  # surface samples per CAD model (cached per part)
    coarse_points: int = 300  # observed points used to rank the hypotheses
    fine_points: int = 1000  # observed points used to refine the best ones
    keep: int = 3  # hypotheses refined with open3d after the ranking
    yaw_steps: int = 8  # rotations tried about the distinct axis of a model with two similar extents
    similar_extent: float = 0.8  # principal variances within this ratio count as similar
    tilt_deg: float = 25.0  # a model with a distinct axis also gets each hypothesis tilted by +-this
    # about the two other axes: the distinct axis of a partial view's PCA is often this far off
    coarse_distance: tuple[float, ...] = (0.15,)  # ranking correspondence distance per round (the last repeats), x d
    coarse_rounds: tuple[int, ...] = (6, 6, 8)  # ranking ICP iterations per round; half the hypotheses go on after each
    grid_cells: int = 40  # the ranking's nearest-point lookup: voxels of d / grid_cells
    schedule: tuple[float, ...] = (0.08, 0.03, 0.012)  # refinement correspondence distances, x d
    iterations: int = 12  # at most, per refinement level
    converged: float = 1e-4  # a level stops when fitness and RMSE change by less than this (relative)
    min_distance_m: float = 0.002  # floor of every distance (depth noise)
    score_distance: float = 0.05  # truncation of the point-to-model distance in the score, x d
    free_space_weight: float = 0.5  # weight of the see-through fraction in the score
    free_space_points: int = 300  # camera-facing model points checked against the depth image
    seed: int = 0

    def __post_init__(self):
        if self.min_points < 3:
            raise ValueError(f"min_points must be >= 3 (a pose needs 3 points), got {self.min_points}")
        if self.model_points < 10 or self.coarse_points < 3 or self.fine_points < self.coarse_points:
            raise ValueError("model_points >= 10, coarse_points >= 3 and fine_points >= coarse_points are required")
        if self.keep < 1 or self.yaw_steps < 1 or not (self.schedule and self.coarse_rounds and self.coarse_distance):
            raise ValueError("keep >= 1, yaw_steps >= 1 and non-empty schedule, coarse_rounds and coarse_distance "
                             "are required")


@dataclass
class MaskPoints:
    """The points a method registers: flat pixel index, role and camera-frame xyz of each."""

    pixel: np.ndarray  # (N,) int64
    role: np.ndarray  # (N,) uint8
    xyz: np.ndarray  # (N, 3) float64, metres, optical frame


@dataclass
class ModelSample:
    """Points sampled on a part's CAD model with what registration needs of them (part frame)."""

    points: np.ndarray  # (M, 3) float64
    normals: np.ndarray  # (M, 3) float64, the faces' outward normals
    diameter_m: float
    axes: np.ndarray  # (3, 3) principal axes as columns, largest variance first
    variances: np.ndarray  # (3,)
    distinct_axis: int | None  # column of ``axes`` whose variance differs from two similar ones
    symmetries: np.ndarray  # (S, 3, 3) rotations of the declared discrete symmetries, identity first
    continuous_axis: np.ndarray | None  # a declared continuous symmetry axis (part frame)
    tree: object  # scipy cKDTree of ``points``
    pcd: object  # open3d PointCloud with normals (the ICP target)
    factors: np.ndarray  # (F, 3, 3) rotation hypotheses less the observed axes (see rotation_factors)
    grid: "NearestGrid"  # approximate nearest model point by voxel lookup (the ranking stage)


@dataclass
class PartFit:
    """The registration of one part: its pose, or why there is none."""

    T_cam_part: np.ndarray | None
    failure: str | None = None
    points: np.ndarray | None = None  # indices into the role's mask points that were registered
    info: dict = field(default_factory=dict)


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid, axes as columns sorted by decreasing variance, variances) of (N, 3) points."""
    c = points.mean(0)
    cov = np.cov((points - c).T) if len(points) > 1 else np.zeros((3, 3))
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return c, V[:, order], w[order]


def assembled_pose(kit, target: str, T_cam_base: np.ndarray) -> np.ndarray:
    """The target's assembled pose from an estimate of its base's pose (the paper's derivation)."""
    return T_cam_base @ kit.T_base_target(target)


def _signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            Q = np.zeros((3, 3))
            Q[list(perm), range(3)] = signs  # model axis i -> observed axis perm[i], with a sign
            out.append(Q)
    return out


_SIGNED_PERMUTATIONS = _signed_permutations()


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def _angle_between_rotations(R1: np.ndarray, R2s: np.ndarray) -> np.ndarray:
    """Geodesic angles (rad) between R1 and each of R2s (S, 3, 3)."""
    tr = np.einsum("ij,sij->s", R1, R2s)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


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
        free_space = _FreeSpace(sample.depth_m, sample.K, max(s.score_distance * d, s.min_distance_m))

        centroid, axes_obs, _ = principal_axes(fine)
        rotations = hypotheses(axes_obs, model, s)
        T_cam_model = np.zeros((len(rotations), 4, 4))
        T_cam_model[:, :3, :3] = rotations
        facing = _facing_centroids(model, rotations, centroid)
        T_cam_model[:, :3, 3] = centroid - np.einsum("hij,hj->hi", rotations, facing)
        T_cam_model[:, 3, 3] = 1.0
        # Ranking: a few ICP iterations of every hypothesis at once (vectorised; one open3d call
        # per hypothesis would cost more in call overhead than in arithmetic), then the score.
        # Successive halving: after each round only the better half goes on iterating.
        T_model_cam = _invert_batch(T_cam_model)
        for r, iterations in enumerate(s.coarse_rounds):
            if r:
                order = np.argsort(scores, kind="stable")
                T_model_cam = T_model_cam[order[: max(s.keep, (len(order) + 1) // 2)]]
            level = s.coarse_distance[min(r, len(s.coarse_distance) - 1)]
            T_model_cam = batched_icp(coarse, model, T_model_cam, max(level * d, s.min_distance_m), iterations)
            scores = batched_scores(_invert_batch(T_model_cam), coarse, model, free_space, s, exact=False)
        T_cam_model = _invert_batch(T_model_cam)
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
            "n_points": int(n), "n_registered": int(len(fine)), "hypotheses": len(rotations), "score": float(score),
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
            result = reg.registration_icp(source_pcd, model.pcd, dist, T_model_cam, estimation,
                                          reg.ICPConvergenceCriteria(converged, converged, iterations))
            if len(result.correspondence_set) >= 3:
                T_model_cam = np.asarray(result.transformation)
        return geometry.invert_T(T_model_cam)

    def score(self, T_cam_model: np.ndarray, observed: np.ndarray, model: ModelSample,
              free_space: "_FreeSpace") -> float:
        """Lower is better (see :func:`batched_scores`)."""
        return float(batched_scores(T_cam_model[None], observed, model, free_space, self.settings)[0])


def _invert_batch(T: np.ndarray) -> np.ndarray:
    """Inverses of (H, 4, 4) rigid transforms."""
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("hij,hj->hi", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def batched_icp(observed: np.ndarray, model: ModelSample, T_model_cam: np.ndarray, max_distance_m: float,
                iterations: int) -> np.ndarray:
    """Point-to-plane ICP of the observed points (camera frame) onto the model for H initial
    transforms at once, (H, 4, 4) -> (H, 4, 4); Tukey weights with k = max_distance_m, as the
    refinement's open3d estimation. Each step linearises the rotation (Gauss-Newton)."""
    from scipy.spatial.transform import Rotation

    T = np.array(T_model_cam, dtype=float)
    H, n = len(T), len(observed)
    k = np.float32(max_distance_m)
    obs = np.asarray(observed, np.float32)
    points, normals = model.grid.points32, model.grid.normals32
    J = np.empty((H, n, 6), np.float32)
    for _ in range(iterations):
        Rt = np.transpose(T[:, :3, :3], (0, 2, 1)).astype(np.float32)
        Q = obs @ Rt + T[:, None, :3, 3].astype(np.float32)  # (H, n, 3) in the model frame
        dist, idx = model.grid.query(Q.reshape(-1, 3))
        dist, idx = dist.reshape(H, n), idx.reshape(H, n)
        normal = normals[idx]
        r = ((Q - points[idx]) * normal).sum(-1)
        w = np.where((dist < k) & (np.abs(r) < k), np.square(1.0 - np.square(r / k)), np.float32(0))
        # d r / d (omega, v) for Q' = Q + omega x Q + v: (Q x normal, normal)
        J[..., 0] = Q[..., 1] * normal[..., 2] - Q[..., 2] * normal[..., 1]
        J[..., 1] = Q[..., 2] * normal[..., 0] - Q[..., 0] * normal[..., 2]
        J[..., 2] = Q[..., 0] * normal[..., 1] - Q[..., 1] * normal[..., 0]
        J[..., 3:] = normal
        Jw = J * w[..., None]
        A = (np.transpose(Jw, (0, 2, 1)) @ J).astype(np.float64)
        b = -(np.transpose(Jw, (0, 2, 1)) @ r[..., None])[..., 0].astype(np.float64)
        ok = ((w > 0).sum(1) >= 6) & (np.abs(np.linalg.det(A)) > 1e-30)
        if not ok.any():
            break
        x = np.zeros((H, 6))
        x[ok] = np.linalg.solve(A[ok] + 1e-12 * np.eye(6), b[ok][..., None])[..., 0]
        dR = Rotation.from_rotvec(x[:, :3]).as_matrix()
        T[:, :3, :3] = dR @ T[:, :3, :3]
        T[:, :3, 3] = np.einsum("hij,hj->hi", dR, T[:, :3, 3]) + x[:, 3:]
    return T


def batched_scores(T_cam_model: np.ndarray, observed: np.ndarray, model: ModelSample, free_space: "_FreeSpace",
                   settings: IcpSettings, exact: bool = True) -> np.ndarray:
    """(H,) scores of H poses, lower is better: the mean squared truncated distance of the
    observed points to the model (/ tau^2, so in 0..1) + weight x the fraction of the model's
    camera-facing points that the depth image sees through (:class:`_FreeSpace`)."""
    tau = max(settings.score_distance * model.diameter_m, settings.min_distance_m)
    T_model_cam = _invert_batch(T_cam_model)
    local = observed @ np.transpose(T_model_cam[:, :3, :3], (0, 2, 1)) + T_model_cam[:, None, :3, 3]
    if exact:
        dist = model.tree.query(local.reshape(-1, 3), distance_upper_bound=tau)[0]
    else:
        dist = model.grid.query(local.reshape(-1, 3))[0]
    dist = dist.reshape(len(T_cam_model), -1)
    fit = np.mean(np.minimum(dist, tau) ** 2, axis=1) / (tau * tau)
    return fit + settings.free_space_weight * free_space.see_through(T_cam_model, model, settings.free_space_points)


class _FreeSpace:
    """Checks model points against the measured depth: a point in front of the measured surface
    by more than ``tolerance_m`` is one the camera would have seen, so the depth contradicts it."""

    def __init__(self, depth_m: np.ndarray, K: np.ndarray, tolerance_m: float):
        self.depth = depth_m
        self.K = np.asarray(K, float)
        self.tol = tolerance_m

    def see_through(self, T_cam_model: np.ndarray, model: ModelSample, n_points: int) -> np.ndarray:
        """(H,) for (H, 4, 4) poses: the fraction of the model's camera-facing points (of about
        ``n_points``) that lie in front of a measured depth; 1 where none faces the camera inside
        the image (implausible), 0 where none of them has a measured depth."""
        step = max(1, len(model.points) // n_points)
        R, t = T_cam_model[:, :3, :3], T_cam_model[:, None, :3, 3]
        Rt = np.transpose(R, (0, 2, 1))
        p = model.points[::step] @ Rt + t
        nrm = model.normals[::step] @ Rt
        facing = ((nrm * p).sum(-1) < 0) & (p[..., 2] > 1e-3)  # normal towards the camera
        H, W = self.depth.shape
        z = np.where(facing, p[..., 2], 1.0)
        u = np.rint(self.K[0, 0] * p[..., 0] / z + self.K[0, 2])
        v = np.rint(self.K[1, 1] * p[..., 1] / z + self.K[1, 2])
        inside = facing & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ui = np.where(inside, u, 0).astype(np.int64)
        vi = np.where(inside, v, 0).astype(np.int64)
        z_obs = self.depth[vi, ui]
        known = inside & (z_obs > 0)
        through = known & (z_obs > p[..., 2] + self.tol)
        n_known = known.sum(1)
        out = np.where(n_known > 0, through.sum(1) / np.maximum(n_known, 1), 0.0)
        return np.where(inside.any(1), out, 1.0)


def _pcd(points: np.ndarray):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pcd


def _facing_centroids(model: ModelSample, rotations: np.ndarray, centroid_cam: np.ndarray) -> np.ndarray:
    """(H, 3) centroids (part frame) of the model points whose normals face a camera looking along
    the mask centroid's ray, under each rotation (H, 3, 3): where the visible surface's centroid
    lies (all the points where none faces it)."""
    view = centroid_cam / max(np.linalg.norm(centroid_cam), 1e-9)
    view_model = np.einsum("hji,j->hi", rotations, view)  # R^T view, per hypothesis
    facing = (model.normals @ view_model.T < 0).astype(np.float64)  # (M, H)
    count = facing.sum(0)
    sums = facing.T @ model.points
    return np.where(count[:, None] > 0, sums / np.maximum(count, 1)[:, None], model.points.mean(0))


def hypotheses(axes_obs: np.ndarray, model: ModelSample, settings: IcpSettings | None = None) -> np.ndarray:
    """(H, 3, 3) rotations R (camera from part) mapping the model's principal axes onto the observed ones
    with every sign and order (proper rotations only); for a model with two similar extents also
    rotations about its distinct axis. See :func:`rotation_factors` for the ones left out."""
    A = np.array(axes_obs, float)
    if np.linalg.det(A) < 0:
        A[:, 2] = -A[:, 2]  # an eigenvector's sign is arbitrary; the factors try both anyway
    return A @ model.factors


def rotation_factors(model_axes: np.ndarray, distinct_axis: int | None, symmetries: np.ndarray,
                     continuous_axis: np.ndarray | None, yaw_steps: int) -> np.ndarray:
    """(F, 3, 3) right factors C of the hypotheses R = A @ C for a proper observed basis A.

    C = Q @ M^T (@ a yaw about the distinct axis), Q a signed permutation, det C = +1. Whether two
    hypotheses are alike does not depend on A (angle(A C1, A C2 S) = angle(C1, C2 S)), so the
    pruning happens once per model: a factor is dropped when a kept one equals it up to a declared
    symmetry (within 5 degrees), or within half a yaw step when yaws are tried.
    """
    cands = [Q @ model_axes.T for Q in _SIGNED_PERMUTATIONS]
    cands = [C for C in cands if np.linalg.det(C) > 0]
    threshold = math.radians(5.0)
    if distinct_axis is not None and yaw_steps > 1:
        u = model_axes[:, distinct_axis]
        yaws = [_rotation_about(u, 2 * math.pi * k / yaw_steps) for k in range(yaw_steps)]
        cands = [C @ Y for C in cands for Y in yaws]
        threshold = math.pi / yaw_steps * 0.999
    kept: list[np.ndarray] = []
    for C in cands:
        if continuous_axis is not None:
            a = continuous_axis
            images = np.einsum("sij,j->si", symmetries, a)  # where the symmetries send the axis
            dup = any(float(np.arccos(np.clip((images @ K.T) @ (C @ a), -1, 1)).min()) < threshold for K in kept)
        else:
            dup = any(float(_angle_between_rotations(C, K @ symmetries).min()) < threshold for K in kept)
        if not dup:
            kept.append(C)
    return np.stack(kept)


def tilted(factors: np.ndarray, model_axes: np.ndarray, distinct_axis: int, tilt_rad: float) -> np.ndarray:
    """Each factor tilted by +-tilt about the two model axes across the distinct one (4 per factor)."""
    out = []
    for C in factors:
        for k in range(3):
            if k != distinct_axis:
                for sign in (1.0, -1.0):
                    out.append(C @ _rotation_about(model_axes[:, k], sign * tilt_rad))
    return np.stack(out)


class NearestGrid:
    """Nearest model point by voxel: every voxel of the model's box (plus a margin) stores the
    model point nearest its centre and that distance, so a query is an index computation and two
    lookups. The point found is within half a voxel diagonal of the nearest one, and so is the
    distance: enough to rank hypotheses, which would otherwise spend most of their time in
    KD-tree queries. A border of empty voxels (infinite distance) catches every point outside."""

    def __init__(self, points: np.ndarray, voxel_m: float, margin_m: float):
        from scipy.spatial import cKDTree

        self.points = points
        self.voxel = float(voxel_m)
        self.origin = points.min(0) - margin_m - self.voxel  # one border voxel below
        inner = np.maximum(np.ceil((points.max(0) + margin_m - points.min(0) + margin_m) / self.voxel), 1)
        self.shape = inner.astype(np.int64) + 2  # and one above
        axes = [self.origin[i] + (np.arange(self.shape[i]) + 0.5) * self.voxel for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        dist, index = cKDTree(points).query(centres)
        border = np.ones(tuple(self.shape), bool)
        border[1:-1, 1:-1, 1:-1] = False
        dist = dist.reshape(tuple(self.shape))
        dist[border] = np.inf
        self.dist = dist.reshape(-1).astype(np.float32)
        self.index = index.astype(np.int32)
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], np.int64)
        self.points32 = points.astype(np.float32)
        self.normals32: np.ndarray | None = None  # set by build_model_sample

    def query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of a near model point per query point (N, 3); inf outside the grid."""
        cell = np.floor((q - self.origin) * (1.0 / self.voxel)).astype(np.int64)
        np.clip(cell, 0, self.shape - 1, out=cell)
        flat = cell @ self.strides
        return self.dist[flat], self.index[flat]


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
# ``--pred icp-gt`` / ``--pred icp-<method>`` (wired in pvra_viz.predictors.methods)


def link_mask_specs(specs: list[str]) -> list[str]:
    """``icp-X`` (no value) next to ``--pred X=VALUE`` on the same command line becomes
    ``icp-X=VALUE``: the masks of that very method, in a spec that a worker process can resolve
    on its own. Other specs are returned unchanged."""
    given = {}
    for spec in specs:
        name, sep, value = str(spec).strip().partition("=")
        if sep and value.strip():
            given.setdefault(name.strip(), value.strip())
    out = []
    for spec in specs:
        name, sep, _ = str(spec).strip().partition("=")
        name = name.strip()
        masks = name[4:] if name.startswith("icp-") else ""
        if not sep and masks and masks != GT_MASKS and masks in given:
            out.append(f"{name}={given[masks]}")
        else:
            out.append(spec)
    return out


def icp_method(name: str, masks: str, dataset=None, kit=None, spec: str | None = None,
               masks_value: str | None = None):
    """The Method of ``--pred icp-gt`` or ``--pred icp-<masks>[=VALUE]``.

    ``icp-gt``: ground-truth masks. ``icp-X=VALUE``: the roles of the method ``X=VALUE`` (a
    checkpoint, a records file, a plugin); ``icp-X``: of the built-in ``X``. Raises MethodError
    naming the spec when the mask method cannot be resolved.
    """
    from pvra_viz.predictors.methods import DerivedMethod, MethodError, PredictorMethod, resolve_method

    spec = spec or name
    if masks == GT_MASKS:
        if masks_value is not None:
            raise MethodError(f"--pred {spec!r}: icp-gt registers the dataset's own masks and takes no file "
                              "(write --pred icp-gt)")
        return PredictorMethod(name, IcpPcaPredictor(GT_MASKS, name=name), spec=spec, kind="builtin",
                               source="CAD-ICP-PCA on the ground-truth masks")
    masks_spec = masks if masks_value is None else f"{masks}={masks_value}"
    try:
        mask_method = resolve_method(masks_spec, dataset, kit=kit)
    except MethodError as e:
        raise MethodError(f"--pred {spec!r}: its masks come from the method {masks_spec!r}, which cannot be "
                          f"used: {e}") from None

    predictor = IcpPcaPredictor(mask_method, name=name)
    return DerivedMethod(name, spec, f"CAD-ICP-PCA on the roles of {mask_method.name} ({mask_method.source})",
                         mask_method, predictor.predict_with_masks, predictor)
