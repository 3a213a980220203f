"""CAD-ICP-PCA (issue 11): poses recovered from ground-truth and predicted masks, failures with
their reasons, the assembled pose derived from the base estimate, no ground-truth pose read."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pvra_viz import geometry
from pvra_viz.predictors import Prediction, Predictor, failed
from pvra_viz.predictors.icp_pca import IcpPcaPredictor, PartFit
from pvra_viz.predictors.icp_types import IcpSettings
from pvra_viz.roles import ROLE_BACKGROUND, ROLE_BASE, ROLE_TARGET


def max_vertex_error_mm(part, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Largest distance between a model vertex at the estimated and at the true pose (mm): the
    MSSD of a part without symmetries."""
    v = np.asarray(part.mesh.vertices)
    gap = geometry.transform_points(T_est, v) - geometry.transform_points(T_gt, v)
    return float(np.linalg.norm(gap, axis=1).max() * 1000)


def without_poses(sample):
    """The sample with its ground-truth poses removed: a method that reads them fails."""
    return replace(sample, T_cam_part={})


def test_icp_gt_recovers_target_and_base_of_an_asymmetric_kit(asym_dataset):
    predictor = IcpPcaPredictor("gt")
    assert isinstance(predictor, Predictor) and predictor.name == "icp-gt"
    kit = asym_dataset.kit
    for key in asym_dataset.keys():
        sample = asym_dataset.sample(*key)
        pred = predictor.predict(without_poses(sample))
        assert pred.failure is None and pred.has_pose, pred.failure
        assert pred.method == "icp-gt" and pred.sample_id == sample.id
        target_mm = max_vertex_error_mm(kit.parts[sample.target], pred.T_cam_target, sample.T_cam_part[sample.target])
        base_mm = max_vertex_error_mm(kit.parts[sample.base], pred.T_cam_base, sample.T_cam_part[sample.base])
        assert target_mm < 3.0 and base_mm < 3.0, (sample.id, target_mm, base_mm)
        T_gt_assembled = sample.T_cam_part[sample.base] @ kit.T_base_target(sample.target)
        assert max_vertex_error_mm(kit.parts[sample.target], pred.T_cam_assembled, T_gt_assembled) < 3.0
        assert pred.time_s is not None and pred.time_s > 0


def test_points_it_used_are_reported_with_their_roles(asym_dataset):
    sample = asym_dataset.sample(1, 0)
    pred = IcpPcaPredictor("gt").predict(sample)
    roles = sample.roles().reshape(-1)
    assert pred.pixel is not None and len(pred.pixel) == len(pred.role) == len(pred.xyz) > 0
    # gt masks: each used point is a pixel of its role in the labels, with a depth, back-projected.
    assert np.array_equal(pred.role, roles[pred.pixel])
    assert set(np.unique(pred.role)) == {ROLE_TARGET, ROLE_BASE}
    v, u = np.divmod(pred.pixel, sample.width)
    z = sample.depth_m[v, u]
    assert np.all(z > 0)
    np.testing.assert_allclose(pred.xyz[:, 2], z, rtol=1e-6)
    np.testing.assert_allclose(pred.xyz[:, 0], (u - sample.K[0, 2]) * z / sample.K[0, 0], atol=1e-6)
    n_target = pred.info["target"]["n_registered"]
    assert int((pred.role == ROLE_TARGET).sum()) == n_target
    assert pred.info["target"]["n_points"] == int(((roles == ROLE_TARGET) & (sample.depth_m.reshape(-1) > 0)).sum())


def _keep_only(sample, part: str, n: int):
    """The sample with all but n of ``part``'s pixels (those with a depth) relabelled background."""
    labels = sample.labels.copy().reshape(-1)
    idx = np.flatnonzero((labels == sample.part_label(part)) & (sample.depth_m.reshape(-1) > 0))
    labels[idx[n:]] = 0
    return replace(sample, labels=labels.reshape(sample.labels.shape))


def test_a_target_with_ten_visible_points_is_a_failure_with_its_reason(asym_dataset):
    sample = _keep_only(asym_dataset.sample(1, 1), "ell", 10)
    pred = IcpPcaPredictor("gt").predict(sample)
    assert not pred.has_pose and pred.T_cam_target is None
    assert pred.failure == "too few target points (ell): 10 < 30"
    assert pred.info["target"]["n_points"] == 10
    # The base is still registered, and its derived assembled pose is given.
    assert pred.T_cam_base is not None and pred.T_cam_assembled is not None
    # The threshold is configurable: with 5 the same 10 points are registered (whatever the pose).
    pred5 = IcpPcaPredictor("gt", IcpSettings(min_points=5)).predict(sample)
    assert pred5.T_cam_target is not None and pred5.failure is None


def test_a_missing_base_is_a_failure_and_gives_no_assembled_pose(asym_dataset):
    sample = _keep_only(asym_dataset.sample(1, 2), "plate", 0)
    pred = IcpPcaPredictor("gt").predict(sample)
    assert pred.failure == "too few base points (plate): 0 < 30"
    assert pred.T_cam_base is None and pred.T_cam_assembled is None and not pred.has_pose
    assert pred.T_cam_target is not None  # the target alone still has its pose


def test_the_assembled_pose_is_exactly_the_base_estimate_times_the_kits_transform(asym_dataset, monkeypatch):
    sample = asym_dataset.sample(1, 3)
    kit = sample.kit
    known_base = geometry.make_T(geometry.rotation_about_axis([0.3, -0.5, 0.8], 0.7)[:3, :3], [0.011, -0.023, 0.41])
    predictor = IcpPcaPredictor("gt")
    register = predictor.register

    def register_with_known_base(sample, part_name, xyz, role=ROLE_TARGET):
        if role == ROLE_BASE:
            return PartFit(known_base.copy(), points=np.arange(len(xyz)), info={"n_points": len(xyz)})
        return register(sample, part_name, xyz, role)

    monkeypatch.setattr(predictor, "register", register_with_known_base)
    pred = predictor.predict(sample)
    assert np.array_equal(pred.T_cam_base, known_base)
    assert np.array_equal(pred.T_cam_assembled, known_base @ kit.T_base_target(sample.target))
    # And without the patch, the same identity holds for its own base estimate.
    own = IcpPcaPredictor("gt").predict(sample)
    assert np.array_equal(own.T_cam_assembled, own.T_cam_base @ kit.T_base_target(sample.target))


class PointSegmenter:
    """A stand-in for a segmentation network: roles of n sampled points, as PVRA gives them
    (here the true ones, optionally with the target's roles wiped)."""

    def __init__(self, name: str = "seg", n_points: int = 3000, drop_target: bool = False):
        self.name = name
        self.n_points = n_points
        self.drop_target = drop_target

    def predict(self, sample) -> Prediction:
        cloud = sample.point_cloud(self.n_points, seed=1)
        role = cloud.role.copy()
        if self.drop_target:
            role[role == ROLE_TARGET] = ROLE_BACKGROUND
        return Prediction(sample.id, self.name, None, None, pixel=cloud.pixel, role=role, xyz=cloud.xyz)


def test_icp_with_another_methods_sparse_roles(asym_dataset):
    segmenter = PointSegmenter("seg")
    predictor = IcpPcaPredictor(segmenter)
    assert predictor.name == "icp-seg"
    sample = asym_dataset.sample(1, 1)
    pred = predictor.predict(without_poses(sample))
    assert pred.failure is None, pred.failure
    assert pred.info["masks"] == "seg"
    kit = sample.kit
    assert max_vertex_error_mm(kit.parts["ell"], pred.T_cam_target, sample.T_cam_part["ell"]) < 3.0
    assert max_vertex_error_mm(kit.parts["plate"], pred.T_cam_base, sample.T_cam_part["plate"]) < 3.0
    # Only the segmenter's points are used (a subset of its pixels), never the dense labels.
    assert set(pred.pixel) <= set(segmenter.predict(sample).pixel)
    # The same from the Prediction itself (what evaluate does with a method it already ran).
    again = predictor.predict_with_masks(sample, segmenter.predict(sample))
    assert np.array_equal(again.T_cam_target, pred.T_cam_target)


def test_masks_that_lack_a_role_or_fail_are_failures_with_the_reason(asym_dataset):
    sample = asym_dataset.sample(1, 0)
    no_target = IcpPcaPredictor(PointSegmenter("seg", drop_target=True)).predict(sample)
    assert no_target.failure.startswith("too few target points (ell): 0 < 30")

    class Failing:
        name = "net"

        def predict(self, sample):
            return failed(sample, "net", "voting failed")

    pred = IcpPcaPredictor(Failing()).predict(sample)
    assert pred.failure == "no masks from 'net': voting failed" and not pred.has_pose

    class Raising:
        name = "broken"

        def predict(self, sample):
            raise RuntimeError("out of memory")

    pred = IcpPcaPredictor(Raising()).predict(sample)
    assert pred.failure == "masks from 'broken' raised RuntimeError: out of memory"


def test_deterministic_across_instances(asym_dataset):
    sample = asym_dataset.sample(1, 2)
    a = IcpPcaPredictor("gt").predict(sample)
    b = IcpPcaPredictor("gt").predict(sample)
    np.testing.assert_allclose(a.T_cam_target, b.T_cam_target, atol=1e-9)
    np.testing.assert_allclose(a.T_cam_base, b.T_cam_base, atol=1e-9)
    assert np.array_equal(a.pixel, b.pixel)


def test_bad_settings_and_masks_are_clear_errors():
    with pytest.raises(ValueError, match="min_points must be >= 3"):
        IcpSettings(min_points=2)
    with pytest.raises(ValueError, match="masks must be 'gt' or a predictor"):
        IcpPcaPredictor("labels")


def test_hypotheses_cover_the_pca_ambiguities_once_per_symmetry():
    import trimesh

    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.kits.spec import ContinuousSymmetry, Part
    from pvra_viz.predictors.icp_pca import build_model_sample
    from pvra_viz.predictors.pca_hypotheses import hypotheses
    from tests.predictors.conftest import asymmetric_kit

    settings = IcpSettings()
    rng = np.random.default_rng(0)
    A = geometry.rotation_about_axis(rng.normal(size=3), 1.0)[:3, :3]  # some observed principal axes
    # An asymmetric part: the 24 proper signed permutations of the principal axes, no tilts.
    ell = build_model_sample(asymmetric_kit().parts["ell"], settings)
    R = hypotheses(A, ell)
    assert ell.distinct_axis is None and len(R) == 24
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-9)
    # A cylinder with its continuous symmetry: only where its axis goes matters (6 ways), each
    # also tilted 4 ways.
    cyl = trimesh.creation.cylinder(radius=0.01, height=0.05, sections=64)
    about_z = ContinuousSymmetry(np.array([0.0, 0, 1]), np.zeros(3))
    model = build_model_sample(Part("rod", cyl, symmetries_continuous=[about_z]), settings)
    assert model.distinct_axis is not None and len(hypotheses(A, model)) == 6 * 5
    # A declared axis of revolution is the distinct axis even where the sampled extents differ
    # (the real sun gear's flat): here a box declared round about Z.
    box = build_model_sample(Part("boxy", trimesh.creation.box(extents=[0.03, 0.02, 0.01]),
                                  symmetries_continuous=[about_z]), settings)
    assert np.allclose(np.abs(box.axes[:, box.distinct_axis]), [0, 0, 1])
    assert len(hypotheses(A, box)) == 6 * 5
    # The demo housing (4-fold about Z): no two hypotheses equal up to a symmetry.
    housing = demo_kit().parts["housing"]
    model = build_model_sample(housing, settings)
    R = hypotheses(A, model)
    for i in range(len(R)):
        for j in range(i):
            angles = [np.degrees(np.arccos(np.clip((np.trace(R[i].T @ R[j] @ S) - 1) / 2, -1, 1)))
                      for S in model.symmetries]
            assert min(angles) > 1.0
