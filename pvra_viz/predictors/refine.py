"""``refine-X``: CAD refinement of any method X's poses, as a method of its own.

PVRA's poses come from voted keypoints: rarely far off, rarely precise, and for a symmetric part
often rotated about its axis (the network must break the symmetry from the view). Starting from
X's target pose and its base pose (X's own, or ``T_cam_assembled @ inv(T_base_target)`` where X
gives only the assembled pose), on the points X labelled target and base:

1. a search over one symmetry period about the part's axis (an n-fold part: 2 pi / n, in
   ``yaw_steps`` candidates; a part without symmetry: the full turn; a continuous symmetry: none,
   the angle is not observable), each candidate a few point-to-plane ICP steps and then scored;
2. robust ICP of the best candidate (point-to-plane with a Tukey kernel, coarse to fine in the
   correspondence distance: the vectorised ICP of CAD-ICP-PCA);
3. the refined pose is kept only where it improves the fit (the score of CAD-ICP-PCA: truncated
   distance of the observed points to the model plus the fraction of the model's visible points
   that the depth image sees through) and moves the part's axis less than ``max_move`` x d (a
   larger jump is more likely a wrong basin than a correction; the twist about the axis is free,
   it is what step 1 searched).

The assembled pose is then ``T_cam_base_refined @ kit.T_base_target(target)`` where the base
was refined, X's own assembled pose where it was not. X's roles, votes and keypoints are kept,
so the viewer shows them as X's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from pvra_viz.geometry import rotation_about_axis
from pvra_viz.kits.symmetry import symmetry_axis
from pvra_viz.predictors import Prediction, failed
from pvra_viz.predictors.batched_icp import batched_icp, invert_batch
from pvra_viz.predictors.icp_pca import IcpPcaPredictor, assembled_pose, predicted_mask_points
from pvra_viz.predictors.icp_types import IcpSettings
from pvra_viz.predictors.method_types import DerivedMethod, Method
from pvra_viz.predictors.pose_score import FreeSpace, batched_scores
from pvra_viz.roles import ROLE_BASE, ROLE_TARGET


@dataclass(frozen=True)
class RefineSettings:
    """Knobs of the refinement; distances relative to the part's diameter d unless named ``_m``."""

    min_points: int = 30            # fewer labelled points of a part: that part is left as X gave it (as CAD-ICP-PCA)
    max_points: int = 500           # observed points used per part (a seeded subset)
    yaw_steps: int = 24             # candidates over one symmetry period
    search_distance: float = 0.10   # ICP correspondence distance of the search, x d
    search_iterations: int = 4
    schedule: tuple[float, ...] = (0.05, 0.02)  # refinement correspondence distances, x d
    iterations: int = 6             # per refinement level
    max_move: float = 0.5           # x d, the furthest a kept refinement may move the part's axis (axis_move_m)
    min_gain: float = 0.03          # a kept refinement lowers the score by at least this fraction
    # Surface samples per CAD model: dense, so that the score's nearest-sample distance does not
    # prefer a pose that puts samples under the noisy points over the true one.
    model_points: int = 8000
    seed: int = 0


def axis_move_m(T_a: np.ndarray, T_b: np.ndarray, axis: np.ndarray, point: np.ndarray, half_length_m: float) -> float:
    """How far a pose moved the part's axis: the larger displacement of the two points
    ``point +- half_length_m * axis`` (part frame) from ``T_b`` to ``T_a``, metres. Translation and
    tilt count; the twist about the axis does not: the refinement searches it on purpose, and a
    correct twist of a 4-fold part can be 45 degrees from the method's (0.53 d at the carrier's
    lobes, which a corner-based guard would refuse)."""
    ends = np.stack([point - half_length_m * axis, point + half_length_m * axis])
    pa = ends @ T_a[:3, :3].T + T_a[:3, 3]
    pb = ends @ T_b[:3, :3].T + T_b[:3, 3]
    return float(np.linalg.norm(pa - pb, axis=1).max())


class CadRefiner:
    """Refines part poses against their CAD models (one cache of model samples per part)."""

    def __init__(self, settings: RefineSettings | None = None):
        self.settings = settings or RefineSettings()
        # The model samples, their nearest-point grid and the scoring of CAD-ICP-PCA.
        self.icp = IcpPcaPredictor("gt", IcpSettings(model_points=self.settings.model_points, seed=self.settings.seed))


    def refine(self, sample, part_name: str, xyz: np.ndarray, T_cam_part: np.ndarray,
               settings: RefineSettings | None = None) -> tuple[np.ndarray, dict]:
        """(pose, info): the refined pose of ``part_name`` from ``T_cam_part`` on its observed
        points ``xyz`` (camera frame, m), or ``T_cam_part`` itself where refining does not help.
        ``settings``: this call's, instead of the refiner's (Snap's coarse pass reaches farther)."""
        return self.refine_starts(sample, part_name, xyz, [T_cam_part], settings)[0]

    def refine_starts(self, sample, part_name: str, xyz: np.ndarray, starts: list[np.ndarray],
                      settings: RefineSettings | None = None) -> list[tuple[np.ndarray, dict]]:
        """:meth:`refine` from each of ``starts`` on the same points, in one batch: each start's
        result is the one :meth:`refine` gives from it alone (the poses of a batch are solved
        independently), at a fraction of the calls (Snap refines from nine starts)."""
        s = settings or self.settings
        part = sample.kit.parts[part_name]
        if len(xyz) < s.min_points:
            return [(T, {"points": int(len(xyz)), "kept": False,
                         "reason": f"too few points ({len(xyz)} < {s.min_points})"}) for T in starts]
        model = self.icp.model(part)
        d = model.diameter_m
        floor = self.icp.settings.min_distance_m
        rng = np.random.default_rng(s.seed)
        obs = xyz if len(xyz) <= s.max_points else xyz[np.sort(rng.choice(len(xyz), s.max_points, replace=False))]
        obs = np.asarray(obs, np.float64)
        free = FreeSpace(np.asarray(sample.depth_m, np.float32), sample.K, max(0.02 * d, floor))

        sym = symmetry_axis(part)
        if sym is None:
            angles = np.linspace(0, 2 * math.pi, 2 * s.yaw_steps, endpoint=False)
            sym = (np.array([0.0, 0.0, 1.0]), part.mesh.bounding_box.centroid, 1)
            axis, point, _ = sym
        else:
            axis, point, n = sym
            angles = np.zeros(1) if n == 0 else np.linspace(0, 2 * math.pi / n, s.yaw_steps, endpoint=False)
        T0s = [np.asarray(T, np.float64) for T in starts]
        turns = [rotation_about_axis(axis, a, point) for a in angles]
        cands = np.stack([T0 @ turn for T0 in T0s for turn in turns])
        # ICP works on T_model_cam (observed points into the model frame).
        T_mc = batched_icp(obs, model, invert_batch(cands), max(s.search_distance * d, floor), s.search_iterations)
        scores = batched_scores(invert_batch(T_mc), obs, model, free, self.icp.settings).reshape(len(T0s), len(angles))
        best = T_mc.reshape(len(T0s), len(angles), 4, 4)[np.arange(len(T0s)), np.argmin(scores, axis=1)]
        for dist in s.schedule:
            best = batched_icp(obs, model, best, max(dist * d, floor), s.iterations)
        T_refs = invert_batch(best)
        before_after = batched_scores(np.stack([T for pair in zip(T0s, T_refs) for T in pair]), obs, model, free,
                                      self.icp.settings).reshape(len(T0s), 2)
        out = []
        for T0, T_ref, (before, after) in zip(T0s, T_refs, before_after):
            move = axis_move_m(T_ref, T0, axis, point, d / 2)
            info = {"points": int(len(xyz)), "kept": False, "score_before": float(before),
                    "score_after": float(after), "move_d": move / d, "yaw_candidates": int(len(angles))}
            if not np.all(np.isfinite(T_ref)):
                info["reason"] = "the refinement diverged"
            elif after >= before * (1 - s.min_gain):
                info["reason"] = "no better fit than the method's pose"
            elif move > s.max_move * d:
                info["reason"] = f"moved {move / d:.2f} d (> {s.max_move} d)"
            else:
                info["kept"] = True
                out.append((T_ref, info))
                continue
            out.append((T0, info))
        return out


class RefinePredictor:
    """``refine-X``: X's prediction (any Predictor, or its Prediction through
    :meth:`refine_prediction`) with both poses refined against the CAD models."""

    def __init__(self, source, name: str | None = None, settings: RefineSettings | None = None):
        self.source = source
        self.name = name or f"refine-{getattr(source, 'name', 'x')}"
        self.refiner = CadRefiner(settings)

    def predict(self, sample) -> Prediction:
        return self.refine_prediction(sample, self.source.predict(sample))

    def refine_prediction(self, sample, given: Prediction) -> Prediction:
        """Refine ``given`` (X's prediction of ``sample``); never raises for a bad prediction."""
        t0 = time.perf_counter()
        if given.T_cam_target is None or given.T_cam_assembled is None:
            return failed(sample, self.name, f"{given.method} gave no pose to refine ({given.failure or 'no reason given'})",
                          pixel=given.pixel, role=given.role, role_prob=given.role_prob, xyz=given.xyz)
        if given.role is None or given.pixel is None:
            return failed(sample, self.name, f"{given.method} labelled no points (refine-X needs X's roles)")
        kit = sample.kit
        T_bt = kit.T_base_target(sample.target)
        T_base0 = given.T_cam_base if given.T_cam_base is not None else given.T_cam_assembled @ np.linalg.inv(T_bt)
        points = predicted_mask_points(sample, given)
        T_target, info_t = self.refiner.refine(sample, sample.target, points.xyz[points.role == ROLE_TARGET],
                                               given.T_cam_target)
        T_base, info_b = self.refiner.refine(sample, sample.base, points.xyz[points.role == ROLE_BASE], T_base0)
        T_asm = assembled_pose(kit, sample.target, T_base) if info_b["kept"] else given.T_cam_assembled
        elapsed = time.perf_counter() - t0
        info = {**given.info, "refine": {"target": info_t, "base": info_b, "time_s": elapsed, "from": given.method}}
        return replace(given, method=self.name, T_cam_target=T_target, T_cam_assembled=T_asm, T_cam_base=T_base,
                       time_s=(given.time_s or 0.0) + elapsed, info=info)


def refine_method(name: str, spec: str, source_method: Method) -> Method:
    """The Method of ``--pred refine-<method>[=VALUE]``: the poses of ``source_method`` (resolved by
    the registry) refined against the CAD models on its roles."""
    predictor = RefinePredictor(source_method, name=name)
    return DerivedMethod(name, spec, f"CAD refinement of {source_method.name} ({source_method.source})",
                         source_method, predictor.refine_prediction, predictor)
