"""What the stages of CAD-ICP-PCA share: their knobs and a part's sampled CAD model.

The hypotheses (:mod:`~pvra_viz.predictors.pca_hypotheses`), the vectorised ICP
(:mod:`~pvra_viz.predictors.batched_icp`) and the score (:mod:`~pvra_viz.predictors.pose_score`)
each read a :class:`ModelSample`; :func:`pvra_viz.predictors.icp_pca.build_model_sample` fills one
per part, because it needs all three. This module imports none of them, so each can import it.

Units: metres. Frames: ``T_a_b`` maps coordinates in frame b into frame a; the model sample is
in the part frame, observed points are in the camera's optical frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    factors: np.ndarray  # (F, 3, 3) rotation hypotheses less the observed axes (see pca_hypotheses.rotation_factors)
    grid: object  # batched_icp.NearestGrid: approximate nearest model point by voxel lookup (the ranking stage)
