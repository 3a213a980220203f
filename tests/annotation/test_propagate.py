"""Propagation (issue 29.2): poses annotated in one image reach the scene's other images through
the camera poses and are snapped there; without camera poses they are tracked image by image; a
large correction (a wrong camera pose, say) leaves the carried pose and flags the image; one
unreadable image is that image's error."""

from __future__ import annotations

import json

import numpy as np

from pvra_viz.annotation.frames import Recording
from pvra_viz.annotation.propagate import carry_through_cameras, propagate, propagation_order
from pvra_viz.annotation.snap import Snapper
from pvra_viz.metrics.mssd import mssd_m
from tests.annotation.capture import moving_camera, unannotated_copy  # noqa: F401  (a fixture)
from tests.datasets.conftest import nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)

STEP = 3


def test_the_order_goes_outwards_from_the_source():
    assert propagation_order([0, 1, 2, 3, 4], 2, [0, 1, 3, 4]) == [(3, 2), (4, 3), (1, 2), (0, 1)]
    assert propagation_order([0, 1, 2, 3], 0, [3]) == [(3, 2)]  # from its neighbour, even one not asked for
    assert propagation_order([5, 7], 5, [5]) == []


def test_through_the_camera_poses_every_image_gets_the_truth(moving_camera, tmp_path):
    root, truth = unannotated_copy(moving_camera, tmp_path, STEP)
    rec = Recording(root)
    images = rec.images[STEP]
    source = images[0]
    # The carried pose of a static part is exact: the camera poses are the generator's.
    frame0, frame1 = rec.frame(STEP, source), rec.frame(STEP, images[1])
    for part, T in truth[source].items():
        np.testing.assert_allclose(carry_through_cameras(frame0.T_world_cam, frame1.T_world_cam, T),
                                   truth[images[1]][part], atol=1e-5)
    steps = []
    done = propagate(rec, Snapper(), STEP, source, truth[source], images[1:], progress=lambda k, n: steps.append(k))
    assert sorted(done.poses) == images[1:] and not done.errors and not done.flagged
    assert steps[-1] == len(images) - 1
    for image, entries in done.poses.items():
        assert {p.part for p in entries} == set(truth[source])
        for p in entries:
            part = rec.kit.parts[p.part]
            assert p.how == "camera poses"
            assert mssd_m(part, p.T_cam_part, truth[image][p.part]) <= 0.02 * part.diameter_m, (image, p.part, p.note)


def test_a_wrong_camera_pose_flags_its_image_and_keeps_the_carried_pose(moving_camera, tmp_path):
    root, truth = unannotated_copy(moving_camera, tmp_path, STEP)
    scene = root / "train" / f"{STEP:06d}"
    cams = json.loads((scene / "scene_camera.json").read_text())
    bad = sorted(int(k) for k in cams)[2]
    cams[str(bad)]["cam_t_w2c"][0] += 40.0  # the recorded camera pose 4 cm off (mm, as BOP)
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    rec = Recording(root)
    images = rec.images[STEP]
    done = propagate(rec, Snapper(), STEP, images[0], truth[images[0]], images[1:])
    assert list(done.flagged) == [bad]
    for p in done.flagged[bad]:
        np.testing.assert_array_equal(p.T_cam_part, p.carried)  # not accepted: left where it was carried
        assert p.flagged
    assert all(not p.flagged for im, ps in done.poses.items() if im != bad for p in ps)


def test_without_camera_poses_it_tracks_from_the_previous_image(moving_camera, tmp_path):
    root, truth = unannotated_copy(moving_camera, tmp_path, STEP, drop_camera_poses=True)
    rec = Recording(root)
    images = rec.images[STEP]
    assert rec.frame(STEP, images[0]).T_world_cam is None
    done = propagate(rec, Snapper(), STEP, images[0], truth[images[0]], images[1:])
    assert sorted(done.poses) == images[1:]
    for image, entries in done.poses.items():
        for p in entries:
            assert p.how == "previous image"
            if p.flagged:  # the camera moved far between the images: left for a look, where it was carried
                np.testing.assert_array_equal(p.T_cam_part, p.carried)
    # The second image starts from the first's poses (tracking), the third from the second's.
    first = {p.part: p.T_cam_part for p in done.poses[images[1]]}
    for p in done.poses[images[2]]:
        np.testing.assert_array_equal(p.carried, first[p.part])


def test_an_unreadable_image_is_that_images_error(moving_camera, tmp_path):
    root, truth = unannotated_copy(moving_camera, tmp_path, STEP)
    rec = Recording(root)
    images = rec.images[STEP]
    (root / "train" / f"{STEP:06d}" / "depth" / f"{images[1]:06d}.png").write_bytes(b"not a png")
    done = propagate(rec, Snapper(), STEP, images[0], truth[images[0]], images[1:])
    assert list(done.errors) == [images[1]] and "depth" in done.errors[images[1]]
    assert sorted(done.poses) == images[2:]


def test_a_scene_camera_file_that_is_no_object_is_named(moving_camera, tmp_path):
    import pytest

    from pvra_viz.datasets.sample import SampleError

    root, _ = unannotated_copy(moving_camera, tmp_path, STEP)
    rec = Recording(root)
    cameras = root / "train" / f"{STEP:06d}" / "scene_camera.json"
    cameras.write_text("[1, 2]")
    with pytest.raises(SampleError, match="scene_camera.json: expected an object keyed by image id, got list"):
        rec.frame(STEP, rec.images[STEP][0])


def test_each_part_is_snapped_with_the_others_where_they_are(moving_camera, tmp_path):
    """The other parts go to Snap as placed: those snapped already in this image at their snapped
    poses, the rest where they were carried (their points are theirs: a sun gear in the housing is
    not pulled onto it)."""
    root, truth = unannotated_copy(moving_camera, tmp_path, STEP, drop_camera_poses=True)  # every part snapped
    rec = Recording(root)
    images = rec.images[STEP]
    snapper = Snapper()
    calls = []
    real_snap = snapper.snap

    def spy(frame, part, T, search=True, placed=None):
        result = real_snap(frame, part, T, search=search, placed=placed)
        calls.append((frame.image, part, T, placed, result.T_cam_part))
        return result

    snapper.snap = spy
    done = propagate(rec, snapper, STEP, images[0], truth[images[0]], images[1:2])
    entries = {p.part: p for p in done.poses[images[1]]}
    assert len(calls) == len(truth[images[0]]) >= 3
    for k, (image, part, T, placed, _) in enumerate(calls):
        assert set(placed) == set(truth[images[0]]) - {part}
        for other, T_other in placed.items():
            earlier = [c for c in calls[:k] if c[1] == other]
            np.testing.assert_array_equal(T_other, entries[other].T_cam_part if earlier else entries[other].carried)
