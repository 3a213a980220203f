"""A Predictor for viewer tests whose every output is known: the ground truth moved by a known
transform, with synthetic votes that go through the real voting code.

- Points: the sample's depth pixels (``n_points`` drawn with a seed), roles = the ground-truth
  labels there, except where ``swap`` says (target <-> base swapped on those points).
- Votes: every target point votes each keypoint at ``DELTA_TARGET @ T_gt_target`` (KpOF), every
  base point at ``DELTA_ASSEMBLED @ T_gt_assembled`` (AKpOF), with 1 mm noise; the votes for
  keypoint ``BAD_KEYPOINT`` of both heads are pushed ``BAD_OFFSET_M`` off, so the fitted pose is
  off until that keypoint is disabled in the inspector (then it is the perturbed pose exactly,
  up to the noise).
- Poses: mean-shift + Kabsch from ``pvra_viz.predictors.voting``.

Importable as a plugin: ``--model tests.viewer.perturbed_predictor:make``.
"""

from __future__ import annotations

import numpy as np

from pvra_viz import geometry, roles
from pvra_viz.predictors import Prediction, failed
from pvra_viz.predictors.voting import mean_shift, fit_pose

DELTA_TARGET = geometry.make_T(geometry.rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(8))[:3, :3],
                               np.array([0.012, -0.006, 0.004]))
DELTA_ASSEMBLED = geometry.make_T(np.eye(3), np.array([-0.010, 0.008, 0.0]))
BAD_KEYPOINT = 2
BAD_OFFSET_M = np.array([0.0, 0.025, 0.0])
NOISE_M = 0.001


def annotated_keypoints(kit, part: str, root="annotations") -> np.ndarray:
    from pvra_viz.keypoints.files import annotation_dir, read_export

    return read_export(annotation_dir(root, kit.name, part), kit.parts[part]).state.points


class PerturbedPredictor:
    def __init__(self, name: str = "perturbed", n_points: int = 3000, swap: set[str] | None = None,
                 annotations_root="annotations", delay_s: float = 0.0, delta_target: np.ndarray = DELTA_TARGET,
                 delta_assembled: np.ndarray = DELTA_ASSEMBLED) -> None:
        self.name = name
        self.delta_target, self.delta_assembled = delta_target, delta_assembled
        self.n_points = n_points
        self.swap = swap or set()   # sample ids whose predicted target / base roles are swapped
        self.annotations_root = annotations_root
        self.delay_s = delay_s
        self.calls: list[str] = []

    def predict(self, sample) -> Prediction:
        import time

        self.calls.append(sample.id)
        if self.delay_s:
            time.sleep(self.delay_s)
        kit = sample.kit
        T_gt_target = sample.T_cam_part.get(sample.target)
        T_cam_base = sample.T_cam_part.get(sample.base)
        if T_gt_target is None or T_cam_base is None:
            return failed(sample, self.name, "target or base not in the scene")
        T_gt_assembled = T_cam_base @ kit.T_base_target(sample.target)
        cloud = sample.point_cloud(n_points=self.n_points, seed=0)
        role = cloud.role.copy()
        if sample.id in self.swap:
            role = swap_roles(role)
        model_kps = annotated_keypoints(kit, sample.target, self.annotations_root)
        rng = np.random.default_rng(0)
        out = {}
        for head, voter_role, T in (("target", roles.ROLE_TARGET, self.delta_target @ T_gt_target),
                                    ("assembled", roles.ROLE_BASE, self.delta_assembled @ T_gt_assembled)):
            voters = np.flatnonzero(cloud.role == voter_role)
            kps = geometry.transform_points(T, model_kps)
            votes = kps[None] + rng.normal(0, NOISE_M, (len(voters), len(kps), 3))
            votes[:, BAD_KEYPOINT] += BAD_OFFSET_M
            result = mean_shift(votes, bandwidth_m=0.01)
            out[head] = (voters, votes.astype(np.float32), result, fit_pose(model_kps, result.keypoints, result.converged))
        return Prediction(
            sample_id=sample.id, method=self.name, T_cam_target=out["target"][3], T_cam_assembled=out["assembled"][3],
            T_cam_base=None, pixel=cloud.pixel, role=role, xyz=cloud.xyz,
            keypoints_target_cam=out["target"][2].keypoints, keypoints_assembled_cam=out["assembled"][2].keypoints,
            votes_target_cam=out["target"][1], votes_assembled_cam=out["assembled"][1],
            voters_target=out["target"][0], voters_assembled=out["assembled"][0],
            inliers_target=out["target"][2].inliers, inliers_assembled=out["assembled"][2].inliers,
            failure=None if out["target"][3] is not None and out["assembled"][3] is not None else "too few votes")


def swap_roles(role: np.ndarray) -> np.ndarray:
    out = role.copy()
    out[role == roles.ROLE_TARGET] = roles.ROLE_BASE
    out[role == roles.ROLE_BASE] = roles.ROLE_TARGET
    return out


def make() -> PerturbedPredictor:
    """The plugin factory (``--model tests.viewer.perturbed_predictor:make``)."""
    return PerturbedPredictor()


def make_shifted() -> PerturbedPredictor:
    """A second plugin whose poses are off the other way (two methods' boxes apart on screen)."""
    return PerturbedPredictor("shifted", delta_target=geometry.make_T(np.eye(3), np.array([-0.015, 0.010, 0.0])),
                              delta_assembled=geometry.make_T(np.eye(3), np.array([0.012, -0.010, 0.0])))
