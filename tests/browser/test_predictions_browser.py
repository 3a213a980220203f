"""Predictions in the Dataset view, in a real browser: solid predicted boxes beside the dashed ground
truth, role confusion, the vote inspector's refit, two methods at once, bad method files.

The method is tests/viewer/perturbed_predictor.py: the ground truth moved by a known transform,
with synthetic votes through the real voting code, so every drawn thing has a known place.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pvra_viz import geometry, roles
from pvra_viz.viewer.prediction_layers import CONFUSION_HEX, CONFUSION_WRONG_BASE, CONFUSION_WRONG_TARGET
from tests.browser.helpers import hue_mask, input_for, look_at, project, render, set_slider, wait_until
from tests.viewer.perturbed_predictor import BAD_KEYPOINT, DELTA_TARGET, PerturbedPredictor, annotated_keypoints

ROOT = Path(__file__).resolve().parents[2]
W, H = 320, 240          # the dataset's images
RW, RH, FOV = 640, 480, 0.7  # renders: a camera close to the target, so box edges are long lines


def _shown_corruption(panel) -> dict | None:
    """The shown sample's corruption, read once (the shown sample is None for a moment while the next loads)."""
    shown = panel.shown.sample
    return None if shown is None else shown.extras.get("corruption")


@pytest.fixture
def annotations(tmp_path) -> Path:
    """The demo kit's committed keypoints, copied (the app may write drafts into its folder)."""
    root = tmp_path / "annotations"
    shutil.copytree(ROOT / "annotations" / "demo", root / "demo")
    return root


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def _close_camera(sample, distance_m: float = 0.16):
    """A camera on the line from the sample's camera to the middle of the target's two poses,
    ``distance_m`` from it (same view direction, closer)."""
    T_t, T_a = _gt_poses(sample)
    centre = (T_t[:3, 3] + T_a[:3, 3]) / 2
    position = centre * (1 - distance_m / np.linalg.norm(centre))
    return look_at(position, centre, up=(0.0, -1.0, 0.0))


def _render(session, camera):
    return render(session, RH, RW, camera, FOV)


def _render_as_sample(session, sample):
    """What the sample's own camera sees (pixels line up with the sample's label image)."""
    fov = float(2 * np.arctan2(H / 2, sample.K[1, 1]))
    return render(session, H, W, (np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)), fov)


def _open(app, open_page):
    page, session = open_page(app)
    page.set_default_timeout(60_000)  # a first software-rendered frame on a busy 2-core machine can take long
    _pick(page, "View", "Dataset")
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=60, what="the first sample")
    return page, session, panel


def _show(panel, step: int, index: int, method: str = "perturbed"):
    panel.go(step, index)
    wait_until(lambda: method in panel.predictions.results, timeout_s=30, what=f"{method}'s prediction")
    return panel.shown.sample


def _visible_sample(panel, step: int) -> int:
    ds = panel.dataset
    for i in range(ds.count(step)):
        s = ds.sample(step, i)
        if (s.labels == s.part_label(s.target)).sum() > 150 and (s.labels == s.part_label(s.base)).sum() > 150:
            return i
    pytest.skip(f"no sample with target and base visible at step {step}")


def _edge_mask(corners_cam, camera, radius_px: float = 2.0) -> np.ndarray:
    """Pixels within ``radius_px`` of the projected 12 edges of a box."""
    import cv2

    seg = geometry.box_edge_segments(corners_cam).reshape(-1, 3)
    uv = project(seg, *camera, FOV, RH, RW).reshape(-1, 2, 2)
    mask = np.zeros((RH, RW), np.uint8)
    for a, b in uv:
        cv2.line(mask, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), 1, int(2 * radius_px) + 1)
    return mask.astype(bool)


def _coverage(colour_mask, corners_cam, camera, exclude=None) -> float:
    """Share of a box's projected edge line (1 px wide) that has the colour within 1 px."""
    import cv2

    line = _edge_mask(corners_cam, camera, 0)
    if exclude is not None:
        line &= ~exclude
    near = cv2.dilate(colour_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return float(near[line].mean()) if line.any() else 0.0


def _boxes(sample, T_cam_target, T_cam_assembled):
    part = sample.kit.parts[sample.target]
    return (geometry.transform_points(T_cam_target, part.bbox_corners),
            geometry.transform_points(T_cam_assembled, part.bbox_corners))


def _gt_poses(sample):
    return sample.T_cam_part[sample.target], sample.T_cam_part[sample.base] @ sample.kit.T_base_target(sample.target)


def test_defaults_with_a_method_solid_boxes_beside_dashed(app_factory, open_page, small_dataset, annotations):
    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.methods.add(PerturbedPredictor(annotations_root=annotations), "test")
    page, session, panel = _open(app, open_page)
    sample = _show(panel, 3, _visible_sample(panel, 3))
    prediction = panel.predictions.results["perturbed"].prediction
    pred_t, pred_a = _boxes(sample, prediction.T_cam_target, prediction.T_cam_assembled)
    gt_t, gt_a = _boxes(sample, *_gt_poses(sample))
    camera = _close_camera(sample)
    gt_edges = _edge_mask(gt_t, camera, 4) | _edge_mask(gt_a, camera, 4)
    pred_edges = _edge_mask(pred_t, camera, 4) | _edge_mask(pred_a, camera, 4)
    only_pred_t = _edge_mask(pred_t, camera) & ~gt_edges
    only_pred_a = _edge_mask(pred_a, camera) & ~gt_edges

    # Every layer as shipped, the camera at the sample's: the panel names the method and its caption.
    page.get_by_text("perturbed: boxes").wait_for(timeout=10000)
    img = _render(session, camera)
    import os, cv2
    if os.environ.get("PVRA_DEBUG_PNG"):
        cv2.imwrite(os.environ["PVRA_DEBUG_PNG"], img[..., ::-1])
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12)
    red = hue_mask(img, roles.ASSEMBLY_BOX_RGB, hue_tol_deg=6, min_sat=0.6)
    solid_green, solid_red = (green & only_pred_t).sum(), (red & only_pred_a).sum()
    assert solid_green > 40 and solid_red > 40, (solid_green, solid_red)
    dashed_green = (green & _edge_mask(gt_t, camera)).sum()
    assert dashed_green > 20
    # Solid against dashed: along its edges the predicted box is drawn over far more of the length.
    assert _coverage(green, pred_t, camera, gt_edges) > _coverage(green, gt_t, camera, pred_edges) + 0.2

    # The method's boxes off, in the page: the solid ones go, the dashed ground truth stays.
    page.get_by_role("checkbox", name="perturbed: boxes", exact=True).click()
    wait_until(lambda: not panel.predictions.rows["perturbed"]["boxes"].value, what="the boxes toggle")
    img = _render(session, camera)
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12)
    red = hue_mask(img, roles.ASSEMBLY_BOX_RGB, hue_tol_deg=6, min_sat=0.6)
    assert (green & only_pred_t).sum() < 0.1 * solid_green and (red & only_pred_a).sum() < 0.1 * solid_red
    assert (green & _edge_mask(gt_t, camera)).sum() > 0.7 * dashed_green


def test_role_confusion_colours_where_roles_were_swapped(app_factory, open_page, small_dataset, annotations):
    app = app_factory(data=small_dataset, annotations_root=annotations)
    probe = app.dataset(str(small_dataset))
    index = next(i for i in range(probe.count(3)) if (probe.sample(3, i).mask(probe.sample(3, i).target).sum() > 150))
    swapped_id = probe.global_id(3, index)
    app.methods.add(PerturbedPredictor(swap={swapped_id}, annotations_root=annotations), "test")
    page, session, panel = _open(app, open_page)
    sample = _show(panel, 3, index)
    _pick(page, "Colour points by", "role confusion")
    wait_until(lambda: panel.predictions.points_drawn, what="the method's points")
    img = _render_as_sample(session, sample)
    wrong_target = hue_mask(img, roles.hex_to_rgb(CONFUSION_HEX[CONFUSION_WRONG_TARGET]), 8, 0.5, 0.5)
    wrong_base = hue_mask(img, roles.hex_to_rgb(CONFUSION_HEX[CONFUSION_WRONG_BASE]), 8, 0.5, 0.5)
    # The base's points were called target: "wrongly labelled target" lies on the base, and the other way round.
    import cv2

    grow = np.ones((5, 5), np.uint8)  # square points spill a pixel or two over the mask's edge
    base_mask = cv2.dilate(sample.mask(sample.base).astype(np.uint8), grow).astype(bool)
    target_mask = cv2.dilate(sample.mask(sample.target).astype(np.uint8), grow).astype(bool)
    assert wrong_target.sum() > 30 and wrong_base.sum() > 10, (wrong_target.sum(), wrong_base.sum())
    assert base_mask[wrong_target].mean() > 0.9, base_mask[wrong_target].mean()
    assert target_mask[wrong_base].mean() > 0.9, target_mask[wrong_base].mean()
    prediction = panel.predictions.results["perturbed"].prediction
    truth = sample.roles().reshape(-1)[prediction.pixel]
    n_base = int((truth == roles.ROLE_BASE).sum())
    page.get_by_text(f"wrongly labelled target {n_base:,}").wait_for(timeout=10000)

    # A sample the test did not swap: no wrong colours.
    other = next(i for i in range(panel.dataset.count(3)) if i != index)
    sample = _show(panel, 3, other)
    wait_until(lambda: panel.predictions.points_drawn, what="the method's points")
    img = _render_as_sample(session, sample)
    assert hue_mask(img, roles.hex_to_rgb(CONFUSION_HEX[CONFUSION_WRONG_TARGET]), 8, 0.5, 0.5).sum() < 5


def test_vote_inspector_refit_moves_the_pose_and_errors_match_the_metrics(app_factory, open_page, small_dataset,
                                                                          annotations):
    from pvra_viz import metrics  # the errors the panel shows must be the metrics module's

    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.methods.add(PerturbedPredictor(annotations_root=annotations), "test")
    page, session, panel = _open(app, open_page)
    sample = _show(panel, 3, _visible_sample(panel, 3))
    preds = panel.predictions
    original = preds.results["perturbed"].prediction
    model_kps = annotated_keypoints(sample.kit, sample.target, annotations)
    T_gt_target, _ = _gt_poses(sample)
    expected_after = _boxes(sample, DELTA_TARGET @ T_gt_target, DELTA_TARGET @ T_gt_target)[0]
    camera = _close_camera(sample)

    def drawn_target_box():
        return np.asarray(preds.layers.boxes[(0, "target")].points).reshape(-1, 3)

    def off_by_m(drawn, expected):
        return np.linalg.norm(drawn[:, None] - expected[None], axis=2).min(1).max()

    # With the bad keypoint in, the fit is pulled off the perturbed pose.
    assert off_by_m(drawn_target_box(), expected_after) > 0.002
    page.get_by_text("Vote inspector").click()
    page.get_by_role("checkbox", name="Show votes", exact=True).click()
    wait_until(lambda: "votes" in preds.layers.vote_nodes, what="the votes")
    # The table: each keypoint's error, as the test computes it from the ground truth.
    truth = geometry.transform_points(T_gt_target, model_kps)
    errors = np.linalg.norm(original.keypoints_target_cam - truth, axis=1) * 1000
    for i, e in enumerate(errors):
        assert f"| {i} | yes | " in preds.keypoint_table.content and f"{e:.2f} |" in preds.keypoint_table.content
    page.get_by_text(f"{errors[BAD_KEYPOINT]:.2f}").first.wait_for(timeout=10000)

    # Switch the bad keypoint off in the page: the pose is the perturbed one, the boxes follow.
    page.get_by_role("checkbox", name=f"Use keypoint {BAD_KEYPOINT}", exact=True).click()
    wait_until(lambda: off_by_m(drawn_target_box(), expected_after) < 0.001, what="the refitted box")
    refitted, scores, _ = preds.shown_prediction(app.methods.get("perturbed"))
    assert not np.allclose(refitted.T_cam_target, original.T_cam_target)
    # The caption's figures are the metrics module's on the refitted pose.
    expected = metrics.score_sample(sample, refitted)
    page.get_by_text(f"T/A: {expected.mssd_target_mm:.1f}/{expected.mssd_assembly_mm:.1f} mm", exact=False).wait_for(timeout=10000)
    page.get_by_text(f"e_step = {expected.e_step:.3f}", exact=False).wait_for(timeout=10000)
    before = preds.results["perturbed"].scores
    assert abs(before.mssd_target_mm - expected.mssd_target_mm) > 0.5
    # And in pixels: the solid green box moved to where the perturbed pose projects.
    img = _render(session, camera)
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12)
    assert (green & _edge_mask(expected_after, camera)).sum() > 40


def test_two_methods_at_once_each_with_its_toggles(app_factory, open_page, small_dataset, annotations):
    from pvra_viz.viewer.prediction_layers import slot_box_hex

    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.methods.add(PerturbedPredictor("first", annotations_root=annotations), "test")
    page, session, panel = _open(app, open_page)
    # The second one as --model loads it (a page cannot name code to import: test_security_browser).
    app.methods.load("model", "tests.viewer.perturbed_predictor:make_shifted", allow_plugins=True)
    page.get_by_text("make_shifted: boxes").wait_for(timeout=20000)
    sample = _show(panel, 3, _visible_sample(panel, 3), "make_shifted")
    wait_until(lambda: "first" in panel.predictions.results, what="the first method")
    second = panel.predictions.results["make_shifted"].prediction
    light_green = roles.hex_to_rgb(slot_box_hex(1)[0])
    camera = _close_camera(sample)
    box2 = _edge_mask(_boxes(sample, second.T_cam_target, second.T_cam_assembled)[0], camera)
    first = panel.predictions.results["first"].prediction
    box1 = _edge_mask(_boxes(sample, first.T_cam_target, first.T_cam_assembled)[0], camera)
    gt_t, gt_a = _boxes(sample, *_gt_poses(sample))
    gt_edges = _edge_mask(gt_t, camera, 4) | _edge_mask(gt_a, camera, 4)
    only2, only1 = box2 & ~box1 & ~gt_edges, box1 & ~box2 & ~gt_edges
    img = _render(session, camera)
    light_before = (hue_mask(img, light_green, 10, 0.3) & only2).sum()
    assert light_before > 30
    assert (hue_mask(img, roles.TARGET_BOX_RGB, 12) & only1).sum() > 30
    # The legend names both.
    page.get_by_text("target box, make_shifted (solid)").wait_for(timeout=5000)
    page.get_by_role("checkbox", name="make_shifted: boxes", exact=True).click()
    wait_until(lambda: not panel.predictions.rows["make_shifted"]["boxes"].value, what="the toggle")
    img = _render(session, camera)
    assert (hue_mask(img, light_green, 10, 0.3) & only2).sum() < 0.15 * light_before
    assert (hue_mask(img, roles.TARGET_BOX_RGB, 12) & only1).sum() > 30


def _untrained_checkpoint(path: Path, annotations: Path, kit_name: str | None = None) -> Path:
    """A real checkpoint file of the small preset (untrained weights), for the demo kit or, with
    ``kit_name``, claiming another kit."""
    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.models.checkpoint import save_checkpoint
    from pvra_viz.models.config import ModelConfig
    from pvra_viz.models.network import PvraNet
    from pvra_viz.models.targets import load_kit_keypoints

    kit = demo_kit()
    cfg = ModelConfig.from_preset("small")
    net = PvraNet(cfg)
    config = {"model": cfg.to_dict(), "kit": {"name": kit_name or kit.name, "order": list(kit.order)},
              "keypoints": load_kit_keypoints(kit, annotations).to_config(),
              "offset_normalisation": cfg.offset_normalisation}
    return save_checkpoint(path, epoch=0, it=0, best_prec=0.0, model_state=net.state_dict(), optimizer_state=None,
                           config=config)


def test_methods_from_the_command_line_and_a_bad_one_notified(app_factory, open_page, small_dataset, annotations,
                                                               tmp_path):
    from pvra_viz.commands.app import add_arguments, load_methods, method_options

    import argparse

    broken = tmp_path / "broken.pth"
    broken.write_bytes(b"not a checkpoint")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", "tests.viewer.perturbed_predictor:make", "--checkpoint", str(broken),
                              "--checkpoint", str(_untrained_checkpoint(tmp_path / "untrained.pth", annotations))])
    app = app_factory(data=small_dataset, annotations_root=annotations)
    load_methods(app, method_options(args), app.dataset(str(small_dataset)), default_demo=False)
    assert [m.name for m in app.methods.methods()] == ["untrained", "make"]
    page, session, panel = _open(app, open_page)
    page.locator(".mantine-Notification-root", has_text="broken.pth").first.wait_for(timeout=15000)
    page.get_by_text("make: boxes").wait_for(timeout=10000)
    page.get_by_text("untrained: boxes").wait_for(timeout=10000)
    # Both run on the shown sample; the untrained network's result is a result too (drawn or a reason).
    wait_until(lambda: {"make", "untrained"} <= set(panel.predictions.results), timeout_s=60, what="both predictions")
    assert "untrained" in panel.predictions.caption.content and "make" in panel.predictions.caption.content


def test_demo_checkpoint_is_the_default_on_the_demo_dataset(app_factory, open_page, tmp_path):
    from pvra_viz.commands.app import load_methods
    from pvra_viz.predictors.pvra import demo_checkpoint_path

    if not demo_checkpoint_path().is_file():
        pytest.skip(f"the demo checkpoint {demo_checkpoint_path()} is not built yet (issue 9)")
    app = app_factory(annotations_root=ROOT / "annotations")
    load_methods(app, [], app.dataset("demo"), default_demo=True)
    assert [m.name for m in app.methods.methods()] == ["pvra"]
    page, session, panel = _open(app, open_page)
    sample = _show(panel, 3, _visible_sample(panel, 3), "pvra")
    prediction = panel.predictions.results["pvra"].prediction
    assert prediction.has_pose, prediction.failure
    camera = _close_camera(sample)
    gt_t, gt_a = _boxes(sample, *_gt_poses(sample))
    pred_t, pred_a = _boxes(sample, prediction.T_cam_target, prediction.T_cam_assembled)
    img = _render(session, camera)
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12)
    red = hue_mask(img, roles.ASSEMBLY_BOX_RGB, hue_tol_deg=6, min_sat=0.6)
    near_pred_t, near_pred_a = (green & _edge_mask(pred_t, camera)).sum(), (red & _edge_mask(pred_a, camera)).sum()
    assert near_pred_t > 40 and near_pred_a > 40
    page.get_by_role("checkbox", name="pvra: boxes", exact=True).click()
    wait_until(lambda: not panel.predictions.rows["pvra"]["boxes"].value, what="the boxes toggle")
    img = _render(session, camera)
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12)
    # What stays green is the dashed ground truth: fewer pixels along the predicted edges, and the
    # ground truth's own edges still drawn.
    assert (green & _edge_mask(pred_t, camera)).sum() < near_pred_t
    assert (green & _edge_mask(gt_t, camera)).sum() > 20


class _WritesAFile:
    """Unpickling this would create a file: a checkpoint must never run it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_bad_checkpoints_are_refused_with_a_notification(app_factory, open_page, small_dataset, annotations, tmp_path):
    import torch

    marker = tmp_path / "pwned"
    crafted = tmp_path / "crafted.pth"
    torch.save({"model_state": _WritesAFile(marker)}, crafted)
    truncated = tmp_path / "truncated.pth"
    torch.save({"model_state": {"w": torch.zeros(100, 100)}}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:2000])
    other_kit = _untrained_checkpoint(tmp_path / "other_kit.pth", annotations, kit_name="nema17_reducer")
    app = app_factory(data=small_dataset, annotations_root=annotations)
    page, session, panel = _open(app, open_page)
    for path in (crafted, truncated, tmp_path / "missing.pth", other_kit):
        input_for(page, "Method").fill(str(path))
        page.get_by_role("button", name="Load method").click()
        page.locator(".mantine-Notification-root", has_text=path.name).first.wait_for(timeout=15000)
        assert page.locator(".mantine-Notification-root", has_text="Cannot load method").count() >= 1
    assert not marker.exists()
    assert app.methods.methods() == []
    # The app keeps going: Next still shows samples, and the panel says no method is loaded.
    page.get_by_role("button", name="Next").click()
    wait_until(lambda: panel.shown.sample is not None and panel.shown.index == 1, what="the next sample")
    page.get_by_text("No method loaded").first.wait_for(timeout=5000)


def test_a_slow_method_runs_in_the_background_and_next_finds_it_prefetched(app_factory, open_page, small_dataset,
                                                                            annotations):
    slow = PerturbedPredictor("slow", annotations_root=annotations, delay_s=1.5)
    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.methods.add(slow, "test")
    page, session, panel = _open(app, open_page)
    panel.go(2, 0)
    # The panel says it is running, and stays responsive: the slider moves while the method works.
    page.get_by_text("Running slow on").first.wait_for(timeout=10000)
    page.get_by_role("button", name="Next").click(no_wait_after=True)
    wait_until(lambda: panel.shown.sample is not None and panel.shown.index == 1, timeout_s=5, what="Next while running")
    wait_until(lambda: "slow" in panel.predictions.results, timeout_s=30, what="the slow prediction")
    # The neighbours were prefetched: their predictions exist before Next is pressed, and Next draws at once.
    neighbour = panel.dataset.global_id(2, 2)
    wait_until(lambda: neighbour in slow.calls and app.methods.cached(panel.dataset, neighbour, app.methods.get("slow")),
               timeout_s=30, what="the prefetched prediction of the next sample")
    calls = len(slow.calls)
    page.get_by_role("button", name="Next").click(no_wait_after=True)
    wait_until(lambda: panel.shown.sample is not None and panel.shown.index == 2, timeout_s=5, what="Next")
    assert "slow" in panel.predictions.results  # drawn with the sample, not after
    assert (0, "target") in panel.predictions.layers.boxes
    assert neighbour not in slow.calls[calls:]  # not run again


class CentroidPredictor(PerturbedPredictor):
    """The perturbed prediction with its target at the centroid of the observed target points: a
    depth scale error moves it as it moves the points, so the clean and the corrupted predictions
    of one sample differ by a known amount."""

    def predict(self, sample):
        import dataclasses

        prediction = super().predict(sample)
        cloud = sample.point_cloud(n_points=self.n_points, seed=0)
        T = np.array(prediction.T_cam_target, float)
        T[:3, 3] = cloud.xyz[cloud.role == roles.ROLE_TARGET].mean(axis=0)
        return dataclasses.replace(prediction, T_cam_target=T)


def _near_colour(img, hex_colour: str, tol: int = 28) -> np.ndarray:
    rgb = np.array(roles.hex_to_rgb(hex_colour), int)
    return (np.abs(img.astype(int) - rgb) <= tol).all(axis=-1)


def test_a_corrupted_sample_keeps_the_clean_prediction_one_toggle_away(app_factory, open_page, small_dataset,
                                                                       annotations):
    """Issue 28.3: with a corruption chosen, *Clean predictions (faint)* draws each method's boxes
    on the clean input too, thin and pale, and the caption says how far the corruption moved them."""
    from pvra_viz.viewer.prediction_layers import clean_box_hex

    method = CentroidPredictor("centroid", annotations_root=annotations)
    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.methods.add(method, "test")
    page, session, panel = _open(app, open_page)
    preds = panel.predictions
    index = _visible_sample(panel, 3)
    clean_sample = _show(panel, 3, index, "centroid")
    assert preds.show_clean.disabled  # nothing to compare with until a corruption is chosen
    for label, box in panel.toggles.items():  # the boxes alone: points and CAD off, in the page
        if box.value:
            page.get_by_role("checkbox", name=label, exact=True).click()
            wait_until(lambda box=box: not box.value, what=f"{label} off")
    page.get_by_role("checkbox", name="centroid: CAD at predicted poses", exact=True).click()
    wait_until(lambda: not preds.rows["centroid"]["cad"].value, what="the method's CAD off")

    _pick(page, "Corruption", "depth_scale")
    wait_until(lambda: _shown_corruption(panel), timeout_s=60,
               what="the corrupted sample")
    for_id = page.locator('label:text-is("Severity")').first.get_attribute("for")
    thumb = page.locator(f'[id="{for_id}"] [role="slider"]')
    wait_until(lambda: thumb.get_attribute("aria-disabled") != "true" and thumb.is_enabled(), timeout_s=30,
               what="the Severity slider enabled in the page")
    set_slider(page, "Severity", "End")  # every depth 5 % too far
    def at_severity_5() -> bool:  # the shown sample is None for a moment while the next one loads
        shown = panel.shown.sample
        return shown is not None and (shown.extras.get("corruption") or {}).get("severity") == 5 \
            and "centroid" in preds.results

    wait_until(at_severity_5, timeout_s=60, what="severity 5 and its prediction")
    corrupted = preds.results["centroid"].prediction
    clean = method.predict(clean_sample)
    move_mm = np.linalg.norm(clean.T_cam_target[:3, 3] - corrupted.T_cam_target[:3, 3]) * 1e3
    assert move_mm > 8, move_mm  # 5 % of about 0.4 m
    camera = _close_camera(clean_sample, 0.25)
    clean_t, clean_a = _boxes(clean_sample, clean.T_cam_target, clean.T_cam_assembled)
    corrupted_t, corrupted_a = _boxes(clean_sample, corrupted.T_cam_target, corrupted.T_cam_assembled)
    others = (_edge_mask(corrupted_t, camera, 5) | _edge_mask(corrupted_a, camera, 5)
              | _edge_mask(_boxes(clean_sample, *_gt_poses(clean_sample))[0], camera, 5))
    faint_target = clean_box_hex(0)[0]
    off = _coverage(_near_colour(_render(session, camera), faint_target), clean_t, camera, others)

    wait_until(lambda: not preds.show_clean.disabled, what="the clean toggle enabled")
    page.get_by_role("checkbox", name="Clean predictions (faint)", exact=True).click()
    wait_until(lambda: "centroid" in preds.clean.results and preds.clean.results["centroid"].is_scored, timeout_s=60,
               what="the clean prediction")
    drawn = preds.clean.results["centroid"].prediction
    assert np.allclose(drawn.T_cam_target, clean.T_cam_target, atol=1e-6)  # the clean sample's, not the corrupted
    page.get_by_text("centroid on the clean input", exact=False).first.wait_for(timeout=30_000)
    page.get_by_text(f"the corruption moved its target {move_mm:.1f} mm", exact=False).first.wait_for(timeout=30_000)
    img = _render(session, camera)
    on = _coverage(_near_colour(img, faint_target), clean_t, camera, others)
    assert on > 0.5 and on > off + 0.4, (on, off)
    # The corrupted prediction is still drawn solid where it was.
    green = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12, min_sat=0.5)
    assert _coverage(green, corrupted_t, camera, _edge_mask(clean_t, camera, 5)) > 0.5

    page.get_by_role("checkbox", name="Clean predictions (faint)", exact=True).click()
    wait_until(lambda: not preds.clean.results, what="the clean prediction put away")
    again = _coverage(_near_colour(_render(session, camera), faint_target), clean_t, camera, others)
    assert again < off + 0.15, (again, off)
