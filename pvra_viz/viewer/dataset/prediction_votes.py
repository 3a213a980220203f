"""The vote inspector's arithmetic, apart from any GUI: a head's votes and modes, the
ground-truth keypoints they should hit, each keypoint's error, and the refit with chosen
keypoints left out (``pvra_viz.predictors.voting.fit_pose``, the fit the predictors use).

Heads: KpOF votes for the keypoints at the target's current pose (cast by target-labelled
points), AKpOF for the same keypoints at its assembled pose (cast by base-labelled points).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pvra_viz import geometry
from pvra_viz.predictors import Prediction
from pvra_viz.predictors.voting import fit_pose

HEADS = {"KpOF (current pose)": "target", "AKpOF (assembled pose)": "assembled"}


@dataclass
class HeadVotes:
    votes: np.ndarray | None      # (M, K, 3) camera frame
    inliers: np.ndarray | None    # (K, M) bool
    keypoints: np.ndarray | None  # (K, 3) the voted keypoints (mean-shift modes)


def head_votes(prediction: Prediction, head: str) -> HeadVotes:
    """``head``: 'target' (KpOF) or 'assembled' (AKpOF)."""
    return HeadVotes(getattr(prediction, f"votes_{head}_cam"), getattr(prediction, f"inliers_{head}"),
                     getattr(prediction, f"keypoints_{head}_cam"))


def model_keypoints(prediction: Prediction, annotated: np.ndarray | None) -> np.ndarray | None:
    """The target's keypoints in its own frame (K, 3): the method's own, when it says which it
    used (``info['model_keypoints_m']``), else the exported annotations of the part."""
    own = prediction.info.get("model_keypoints_m") if prediction.info else None
    if own is not None:
        return np.asarray(own, float).reshape(-1, 3)
    return None if annotated is None else np.asarray(annotated, float)


def ground_truth_poses(sample) -> dict[str, np.ndarray | None]:
    """The target's ground-truth current and assembled poses ({'target', 'assembled'} -> 4x4)."""
    kit = sample.kit
    T_cam_target = sample.T_cam_part.get(sample.target)
    T_cam_base = sample.T_cam_part.get(sample.base)
    T_cam_assembled = None if T_cam_base is None else T_cam_base @ kit.T_base_target(sample.target)
    return {"target": T_cam_target, "assembled": T_cam_assembled}


def ground_truth_keypoints(sample, model_kps: np.ndarray, head: str) -> np.ndarray | None:
    """(K, 3) the model keypoints at the head's ground-truth pose, camera frame."""
    T = ground_truth_poses(sample)[head]
    return None if T is None else geometry.transform_points(T, model_kps)


def keypoint_errors_mm(voted: np.ndarray | None, truth: np.ndarray | None) -> np.ndarray | None:
    """(K,) distance in mm between each voted keypoint and its ground truth (NaN where no vote)."""
    if voted is None or truth is None or len(voted) != len(truth):
        return None
    return np.linalg.norm(np.asarray(voted, float) - np.asarray(truth, float), axis=1) * 1000.0


def refit(prediction: Prediction, model_kps: np.ndarray, disabled: dict[str, set[int]], target_part=None) -> Prediction:
    """A copy of ``prediction`` whose poses are refitted without the ``disabled`` keypoints of each
    head ({'target': {2}, 'assembled': set()}). A head with nothing disabled keeps the method's
    own pose; one left with fewer than 3 usable keypoints has no pose, and the failure says why.
    Where the method turned its target pose by a twist code (``info['twist']``), the refitted
    target pose is turned by the same code (``target_part``: the target's kit part)."""
    changes: dict = {}
    reasons = []
    for head in ("target", "assembled"):
        off = disabled.get(head) or set()
        voted = getattr(prediction, f"keypoints_{head}_cam")
        if not off or voted is None:
            continue
        use = np.ones(len(voted), bool)
        use[[i for i in off if 0 <= i < len(voted)]] = False
        T = fit_pose(model_kps, voted, use)
        twist = (prediction.info or {}).get("twist") or {}
        if head == "target" and T is not None and twist.get("applied") and target_part is not None:
            from pvra_viz.models.twist import apply_twist

            T, _ = apply_twist(target_part, T, np.asarray(twist["code"], float))
        changes[f"T_cam_{head}"] = T
        if T is None:
            reasons.append(f"refit of the {head} pose: fewer than 3 usable keypoints left")
    if not changes:
        return prediction
    info = dict(prediction.info or {})
    info["refit_disabled"] = {h: sorted(v) for h, v in disabled.items() if v}
    failure = "; ".join(reasons) if reasons else (None if prediction.has_pose else prediction.failure)
    return dataclasses.replace(prediction, failure=failure, info=info, **changes)
