"""Issue 28.1: every corruption does what its level says, in its units, on frames built so that the
answer is known (a flat table at 0.5 m, a box-shaped target in front of it); severity 0 is the
clean sample; a seed gives the same bytes; the ground truth never changes."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz.datasets.corrupted import CorruptedDataset, parse_corruption
from pvra_viz.datasets.corruptions import (CORRUPTIONS, FAMILIES, CorruptionError, corrupt, describe_level,
                                           get_corruption)
from pvra_viz.datasets.sample import Sample
from pvra_viz.kits.demo import demo_kit

H, W = 240, 320
FX = 500.0
TABLE_M, TARGET_M = 0.5, 0.45
BOX = (slice(80, 160), slice(110, 210))  # the target's pixels


@pytest.fixture(scope="module")
def kit():
    return demo_kit()


def frame(kit, depth_m: float = TABLE_M, target: bool = True) -> Sample:
    rng = np.random.default_rng(0)
    rgb = (rng.random((H, W, 3)) * 180 + 40).astype(np.uint8)  # mid-tones: nothing clips by itself
    depth = np.full((H, W), depth_m, np.float32)
    labels = np.zeros((H, W), np.uint8)
    if target:
        depth[BOX] = TARGET_M
        labels[BOX] = kit.order.index(kit.step(1).target) + 1
    K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]])
    T = {n: np.eye(4) for n in kit.order[:2]}
    return Sample(id="stage_1/7", step=1, index=0, kit=kit, rgb=rgb, depth_m=depth, K=K, T_cam_part=T,
                  labels=labels, source="a test frame")


def test_every_corruption_has_five_levels_a_family_and_a_physical_description():
    assert len(CORRUPTIONS) >= 15 and set(FAMILIES) == {"depth sensor", "reflections", "calibration",
                                                         "lighting and colour", "occlusion"}
    for c in CORRUPTIONS.values():
        assert len(c.levels) == 5
        texts = [describe_level(c, s) for s in range(1, 6)]
        assert len(set(texts)) == 5, c.name  # each level says something else


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_severity_zero_is_the_clean_sample_and_a_seed_gives_the_same_bytes(kit, name):
    s = frame(kit)
    assert corrupt(s, name, 0) is s
    a, b = corrupt(s, name, 3, seed=5), corrupt(s, name, 3, seed=5)
    for attr in ("rgb", "depth_m", "K", "labels"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr))
    changed = [attr for attr in ("rgb", "depth_m", "K", "labels")
               if not np.array_equal(getattr(a, attr), getattr(s, attr))]
    assert changed, f"{name} at severity 3 changed nothing"
    # The ground truth stays the truth; the clean sample is not modified in place.
    assert a.T_cam_part is s.T_cam_part or all(np.array_equal(a.T_cam_part[k], s.T_cam_part[k]) for k in s.T_cam_part)
    clean = frame(kit)
    for attr in ("rgb", "depth_m", "K", "labels"):
        np.testing.assert_array_equal(getattr(s, attr), getattr(clean, attr))
    assert a.extras["corruption"] == {"name": name, "severity": 3, "seed": 5}


@pytest.mark.parametrize("severity", [1, 3, 5])
def test_depth_noise_has_the_stated_sigma_on_a_flat_patch_and_grows_with_z_squared(kit, severity):
    level_mm = get_corruption("depth_noise").level(severity)
    for z in (0.5, 1.0):
        s = frame(kit, depth_m=z, target=False)
        noisy = corrupt(s, "depth_noise", severity, seed=1)
        sigma_mm = float(np.std(noisy.depth_m - s.depth_m)) * 1000
        assert sigma_mm == pytest.approx(level_mm * (z / 0.5) ** 2, rel=0.03)


@pytest.mark.parametrize("name", ["holes_random", "holes_blobs"])
def test_holes_take_the_stated_fraction(kit, name):
    for severity in (1, 3, 5):
        out = corrupt(frame(kit), name, severity, seed=2)
        assert float((out.depth_m == 0).mean()) == pytest.approx(get_corruption(name).level(severity), rel=0.1, abs=0.005)


def test_edge_dropout_empties_a_band_of_the_stated_width_around_the_target(kit):
    s = frame(kit)
    for severity in (1, 4):
        w = get_corruption("edge_dropout").level(severity)
        out = corrupt(s, "edge_dropout", severity)
        empty = out.depth_m == 0
        row = empty[120]  # across the target's left edge at u = 110 (the jump lies between 109 and 110)
        assert row[110 - w: 110 + w].all() and not row[:110 - w - 1].any() and not row[110 + w + 1:200].any()


def test_flying_pixels_lie_between_the_near_and_the_far_side(kit):
    s = frame(kit)
    out = corrupt(s, "flying_pixels", 5)
    moved = out.depth_m != s.depth_m
    assert moved.sum() > 100
    assert ((out.depth_m[moved] >= TARGET_M - 1e-6) & (out.depth_m[moved] <= TABLE_M + 1e-6)).all()
    assert not moved[:, :100].any()  # far from any discontinuity nothing moves


def test_flying_pixels_take_the_stated_share_of_a_jumps_band_and_none_beside_a_hole(kit):
    """The 2-px band of the target's outline (its jump of 5 cm to the table) is the band: at
    severity 3 about 60 % of it flies, each pixel between the 5x5 window's near and far side; a
    hole in a sloping patch of the table is no jump, and the table around it keeps its depth."""
    s = frame(kit)
    s.depth_m[20:44, 30:54] += np.float32(0.0005) * np.arange(24, dtype=np.float32)  # a gentle slope, no jump
    s.depth_m[30:34, 40:44] = 0  # with a hole in it, far from the target
    inside = np.zeros((H, W), bool)
    inside[BOX[0].start - 2: BOX[0].stop + 2, BOX[1].start - 2: BOX[1].stop + 2] = True
    inside[BOX[0].start + 2: BOX[0].stop - 2, BOX[1].start + 2: BOX[1].stop - 2] = False  # the outline's 2-px band, both sides
    out = corrupt(s, "flying_pixels", 3, seed=1)
    moved = out.depth_m != s.depth_m
    assert not (moved & ~inside).any()  # the hole's surroundings and everything else as measured
    assert moved[inside].mean() == pytest.approx(get_corruption("flying_pixels").level(3), abs=0.05)
    assert ((out.depth_m[moved] > TARGET_M) & (out.depth_m[moved] < TABLE_M)).mean() > 0.95


def test_disparity_steps_grow_with_the_stated_disparity_step(kit):
    s = frame(kit, target=False)
    ramp = np.linspace(0.45, 0.55, W, dtype=np.float32)[None, :].repeat(H, 0)
    s.depth_m = ramp
    for severity in (2, 5):
        q = get_corruption("disparity_steps").level(severity)
        out = corrupt(s, "disparity_steps", severity)
        levels = np.unique(out.depth_m[0])
        steps = np.diff(levels)
        expected = 0.5 ** 2 * q / (FX * 0.05)  # z^2 q / (f B) at 0.5 m
        near = np.abs(levels[:-1] - 0.5) < 0.01
        assert np.median(steps[near]) == pytest.approx(expected, rel=0.05)


def test_depth_scale_focal_length_and_principal_point_are_the_stated_amounts(kit):
    s = frame(kit)
    for severity in (1, 5):
        pct = get_corruption("depth_scale").level(severity)
        out = corrupt(s, "depth_scale", severity)
        np.testing.assert_allclose(out.depth_m, s.depth_m * (1 + pct / 100), rtol=1e-6)
        f = get_corruption("focal_length").level(severity)
        out = corrupt(s, "focal_length", severity)
        assert out.K[0, 0] == pytest.approx(FX * (1 + f / 100)) and out.K[1, 1] == pytest.approx(FX * (1 + f / 100))
        np.testing.assert_array_equal(out.depth_m, s.depth_m)
        shift = get_corruption("principal_point").level(severity)
        out = corrupt(s, "principal_point", severity, seed=severity)
        assert float(np.hypot(out.K[0, 2] - s.K[0, 2], out.K[1, 2] - s.K[1, 2])) == pytest.approx(shift)


def test_colour_registration_moves_the_colour_by_the_stated_pixels(kit):
    import cv2

    s = frame(kit)
    for severity in (2, 5):
        out = corrupt(s, "colour_registration", severity, seed=3)
        a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (s.rgb, out.rgb))
        (dx, dy), _ = cv2.phaseCorrelate(a, b)
        assert float(np.hypot(dx, dy)) == pytest.approx(get_corruption("colour_registration").level(severity), abs=0.3)
        np.testing.assert_array_equal(out.depth_m, s.depth_m)


def test_exposure_changes_linear_light_by_the_stated_stops_and_white_balance_warms(kit):
    s = frame(kit)
    lin = (s.rgb.astype(float) / 255) ** 2.2
    for severity in (1, 3):
        stops = get_corruption("darker").level(severity)
        out = (corrupt(s, "darker", severity).rgb.astype(float) / 255) ** 2.2
        assert out.mean() / lin.mean() == pytest.approx(2 ** stops, rel=0.03)
    brighter = corrupt(s, "brighter", 5).rgb
    assert (brighter == 255).mean() > 0.3  # highlights clip, as a sensor's do
    warm = corrupt(s, "white_balance", 4).rgb.astype(float)
    assert warm[..., 0].mean() / warm[..., 2].mean() > 1.5 * s.rgb[..., 0].mean() / s.rgb[..., 2].mean()


def test_low_light_keeps_the_brightness_and_adds_noise_that_grows_with_the_stops(kit):
    s = frame(kit)
    flat = s.rgb.copy()
    flat[:] = 128
    flat[0] = 0  # not a constant image (that has no colour to corrupt): one dark row
    s.rgb = flat
    noise = []
    for severity in (1, 3, 5):
        out = corrupt(s, "low_light", severity, seed=4).rgb[1:].astype(float)
        assert abs(out.mean() - 128) < 3
        noise.append(out.std())
    assert noise[0] < noise[1] < noise[2] and noise[2] > 4 * noise[0] / 2


def test_motion_blur_smooths_the_colour_only(kit):
    s = frame(kit)
    out = corrupt(s, "motion_blur", 5, seed=1)
    assert out.rgb.astype(float).std() < 0.6 * s.rgb.astype(float).std()  # the random texture averages out
    np.testing.assert_array_equal(out.depth_m, s.depth_m)


@pytest.mark.parametrize("severity", [1, 3, 5])
def test_motion_blur_spreads_a_point_into_a_line_of_the_stated_length(kit, severity):
    """The point spread is the camera's path: a white dot on black becomes a line of the level's
    length in pixels, through the dot, its light kept."""
    s = frame(kit)
    dots = [(H // 4, W // 4), (H // 2, W // 2), (3 * H // 4, 3 * W // 4)]  # farther apart than any blur
    s.rgb = np.zeros_like(s.rgb)
    for v, u in dots:
        s.rgb[v, u] = 255
    length = get_corruption("motion_blur").level(severity)
    out = corrupt(s, "motion_blur", severity, seed=2).rgb[..., 0].astype(float)
    for v, u in dots:
        r = length
        patch = out[v - r:v + r + 1, u - r:u + r + 1]
        assert patch.sum() == pytest.approx(255, abs=length / 2 + 1)  # each pixel rounded once
        ys, xs = np.nonzero(patch > 0)
        pts = np.stack([xs - r, ys - r], 1).astype(float)
        extent = max(np.linalg.norm(a - b) for a in pts for b in pts)
        assert length - 2 <= extent <= length + 1, (severity, extent)  # its ends rounded to pixels
        direction = pts[np.argmax(np.linalg.norm(pts, axis=1))]
        direction /= np.linalg.norm(direction)
        across = np.abs(pts @ np.array([-direction[1], direction[0]]))
        assert across.max() <= 1.0, across.max()  # one line through the dot


def test_specular_highlights_take_the_stated_share_of_the_parts_pixels(kit):
    s = frame(kit)
    parts = s.labels > 0
    for severity in (2, 5):
        out = corrupt(s, "specular", severity, seed=1)
        hit = parts & (out.depth_m != s.depth_m)
        assert hit.sum() / parts.sum() == pytest.approx(get_corruption("specular").level(severity), abs=0.01)
        assert ((out.depth_m == 0) & parts).sum() > 0.5 * hit.sum()  # the core: no depth
        assert out.rgb[hit].mean() > 230  # saturated colour where it shines
        assert not (out.depth_m != s.depth_m)[~parts].any()  # only on the kit's parts


def test_occlusion_covers_the_stated_share_of_the_target_in_front_and_relabels_it(kit):
    s = frame(kit)
    target = s.labels == s.part_label(s.target)
    for severity in (1, 3, 5):
        out = corrupt(s, "occlusion", severity, seed=severity)
        covered = target & (out.labels == 0)
        assert covered.sum() / target.sum() == pytest.approx(get_corruption("occlusion").level(severity), abs=0.01)
        region = out.labels != s.labels
        assert (out.depth_m[covered] < s.depth_m[covered]).all()  # in front of what it covers
        assert not (out.labels[~covered] != s.labels[~covered]).any()  # labels change only under it
        assert region.sum() == covered.sum()


def test_bad_names_and_severities_are_one_clear_line(kit):
    with pytest.raises(CorruptionError, match="unknown corruption 'fog'; choose from depth_noise"):
        corrupt(frame(kit), "fog", 1)
    with pytest.raises(CorruptionError, match="severity 6: choose 0 \\(clean\\) or 1 .. 5"):
        corrupt(frame(kit), "depth_noise", 6)
    with pytest.raises(CorruptionError, match="write NAME:SEVERITY"):
        parse_corruption("depth_noise")
    assert parse_corruption("occlusion:4") == ("occlusion", 4)
    grey = frame(kit)
    grey.rgb = np.zeros_like(grey.rgb)
    with pytest.raises(CorruptionError, match="white_balance needs a colour image"):
        corrupt(grey, "white_balance", 2)


def test_a_corrupted_dataset_keeps_ids_and_ground_truth_and_gives_the_corrupted_cloud(tiny_dataset):
    ds = tiny_dataset
    cd = CorruptedDataset(ds, "holes_random", 5, seed=0)
    assert list(cd.keys()) == list(ds.keys()) and len(cd) == len(ds)
    key = next(iter(ds.keys()))
    clean, corrupted = ds.sample(*key), cd.sample(*key)
    assert corrupted.id == clean.id == cd.global_id(*key) and cd.locate(clean.id) == key
    for part, T in clean.T_cam_part.items():
        np.testing.assert_array_equal(corrupted.T_cam_part[part], T)
    _, cloud = cd.sample_with_cloud(*key)
    _, clean_cloud = ds.sample_with_cloud(*key)
    assert len(cloud) == int((corrupted.depth_m > 0).sum()) < 0.7 * len(clean_cloud)
    assert cd.spec == "holes_random:5" and "holes_random:5" in repr(cd)
    assert cd.sample_with_cloud(*key)[0].extras["corruption"] == {"name": "holes_random", "severity": 5, "seed": 0}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_the_reader_applies_each_corruption_where_it_is_cheapest_with_the_bytes_of_corrupt(tiny_dataset, name):
    """Depth and intrinsics before the back-projection, colour on the decoding thread, what a depth
    corruption paints after: whatever the path, the sample and its cloud are those of corrupt()."""
    ds = tiny_dataset
    for key in list(ds.keys())[:2]:
        inside, cloud = CorruptedDataset(ds, name, 4, seed=3).sample_with_cloud(*key, n_points=400, seed=2)
        outside = corrupt(ds.sample(*key), name, 4, seed=3)
        for attr in ("rgb", "depth_m", "K", "labels"):
            np.testing.assert_array_equal(getattr(inside, attr), getattr(outside, attr), err_msg=f"{name} {attr}")
        again = outside.point_cloud(n_points=400, seed=2)
        np.testing.assert_array_equal(cloud.pixel, again.pixel)
        np.testing.assert_array_equal(cloud.rgb, again.rgb)  # a painted pixel's new colour is in the cloud too
        np.testing.assert_array_equal(cloud.role, again.role)
        np.testing.assert_allclose(cloud.xyz, again.xyz)
        assert inside.extras["corruption"] == {"name": name, "severity": 4, "seed": 3}
        np.testing.assert_array_equal(CorruptedDataset(ds, name, 4, seed=3).sample(*key).rgb, outside.rgb)


def test_facing_at_is_normal_image_facing_on_the_pixels_asked_for(kit):
    from pvra_viz.datasets.sample import facing_at, normal_image

    s = frame(kit)
    z = s.depth_m.copy()
    z[BOX] += np.linspace(0, 0.03, BOX[1].stop - BOX[1].start, dtype=np.float32)[None, :]  # a slanted target
    z[100:104, 150:160] = 0  # a hole: one-sided and no derivatives around it
    n = normal_image(z, s.K)
    u = (np.arange(W, dtype=np.float32) - np.float32(s.K[0, 2])) / np.float32(s.K[0, 0])
    v = (np.arange(H, dtype=np.float32) - np.float32(s.K[1, 2])) / np.float32(s.K[1, 1])
    norm = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1)
    whole = -(n[..., 0] * u[None, :] + n[..., 1] * v[:, None] + n[..., 2]) / norm
    idx = np.random.default_rng(0).choice(H * W, 5000, replace=False)
    np.testing.assert_array_equal(facing_at(z, s.K, idx), whole.reshape(-1)[idx])
    # The flat table's normal is the optical axis: its cosine with a pixel's ray is 1 / |ray|.
    table = np.array([5 * W + 5, 120 * W + 100])
    np.testing.assert_allclose(facing_at(z, s.K, table), 1 / norm.reshape(-1)[table], rtol=1e-5)
    assert facing_at(z, s.K, np.array([120 * W + 160]))[0] < 0.96  # the slanted target faces away (18 degrees)


def test_first_stable_is_a_stable_argsort_cut_short():
    from pvra_viz.datasets.corruptions import _first_stable

    rng = np.random.default_rng(1)
    values = rng.integers(0, 20, 3000).astype(np.float32)  # many ties
    for n in (0, 1, 7, 150, 2999, 3000, 5000):
        np.testing.assert_array_equal(_first_stable(values, n), np.argsort(values, kind="stable")[:n])


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("corrupt") / "demo"
    generate(demo_kit(), out, SynthConfig(views_per_step=1, width=160, height=120, seed=3), progress=False)
    return open_dataset(out)


def test_low_lights_noise_is_drawn_ahead_on_the_reading_thread_with_the_same_bytes_either_way(kit):
    """The reader draws low light's noise bytes while the colour image decodes; whichever thread
    gets there first, the image is corrupt()'s."""
    from pvra_viz.datasets.corrupted import ReadThrough

    s = frame(kit)
    expected = corrupt(s, "low_light", 3, seed=4).rgb
    ahead = ReadThrough("low_light", 3, 4, s.id, kit, s.step, s.index)
    ahead(s.depth_m, s.K, s.labels)  # the reading thread first: the bytes are drawn here
    assert ahead._drawn is not None
    np.testing.assert_array_equal(ahead.colour(s.rgb), expected)
    late = ReadThrough("low_light", 3, 4, s.id, kit, s.step, s.index)
    np.testing.assert_array_equal(late.colour(s.rgb), expected)  # the decoding thread first: it draws them
    late(s.depth_m, s.K, s.labels)  # and the reading thread then draws nothing more
    assert not np.array_equal(corrupt(s, "low_light", 3, seed=5).rgb, expected)


@pytest.mark.parametrize("name", ["specular", "occlusion"])
def test_a_paint_goes_on_in_whichever_thread_comes_second_once_with_the_bytes_of_corrupt(kit, name):
    """A depth corruption that paints (highlights, an occluder) paints the decoded image on the
    decoding thread when the depth is measured first, on the reading thread when the image decoded
    first, and in finish() for a reader with no decoding thread: the same image each time, once."""
    from pvra_viz.datasets.corrupted import ReadThrough

    s = frame(kit)
    expected = corrupt(s, name, 3, seed=2).rgb
    assert not np.array_equal(expected, s.rgb)

    def through():
        return ReadThrough(name, 3, 2, s.id, kit, s.step, s.index)

    measured_first = through()
    measured_first(s.depth_m, s.K, s.labels)
    image = measured_first.colour(s.rgb.copy())  # the decoding thread, second: it paints
    np.testing.assert_array_equal(image, expected)
    sample = Sample(**{**s.__dict__, "rgb": image})
    assert measured_first.finish(sample) is False  # painted before the cloud took its colours
    np.testing.assert_array_equal(sample.rgb, expected)  # and not painted twice

    decoded_first = through()
    image = decoded_first.colour(s.rgb.copy())
    np.testing.assert_array_equal(image, s.rgb)  # nothing measured yet: the image as decoded
    decoded_first(s.depth_m, s.K, s.labels)  # the reading thread, second: it paints that image
    np.testing.assert_array_equal(image, expected)
    assert decoded_first.finish(Sample(**{**s.__dict__, "rgb": image})) is False

    no_hook = through()
    no_hook(s.depth_m, s.K, s.labels)
    sample = Sample(**{**s.__dict__, "rgb": s.rgb.copy()})
    assert no_hook.finish(sample) is True  # painted here: a cloud made before takes the new colours
    np.testing.assert_array_equal(sample.rgb, expected)


def test_specular_on_a_constant_image_decoded_second_is_still_one_clear_line(kit):
    from pvra_viz.datasets.corrupted import ReadThrough

    s = frame(kit)
    grey = np.full_like(s.rgb, 128)
    rt = ReadThrough("specular", 3, 0, s.id, kit, s.step, s.index)
    rt(s.depth_m, s.K, s.labels)
    np.testing.assert_array_equal(rt.colour(grey), 128)  # left unpainted
    with pytest.raises(CorruptionError, match="specular needs a colour image"):
        rt.finish(Sample(**{**s.__dict__, "rgb": grey}))
