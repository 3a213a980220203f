"""The framing maths of the Dataset and Failures views: every box corner inside the image, with
the margin, from the sample camera's direction, and as close as that allows."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz.kits.demo import demo_kit
from pvra_viz.viewer.framing import frame_points, project


def _boxes_of_a_step(distance_m: float, offset=(0.08, -0.05)):
    kit = demo_kit()
    step = kit.step(1)
    T = np.eye(4)
    T[:3, 3] = (offset[0], offset[1], distance_m)
    corners = []
    for name in (step.target, step.base):
        c = kit.parts[name].bbox_corners
        corners.append(c @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(corners)


@pytest.mark.parametrize("aspect", [4 / 3, 0.6, 2.2])
def test_boxes_project_inside_the_image_with_the_margin_and_fill_it(aspect):
    corners = _boxes_of_a_step(0.5)
    fov_y, margin, height = np.deg2rad(45), 0.15, 600
    width = round(height * aspect)
    f = frame_points(corners, fov_y, aspect, margin=margin)
    uv = project(f, corners, width, height)
    half = np.array([width / 2, height / 2])
    extent = np.abs(uv - half) / half          # 0 at the centre, 1 at the border
    assert (extent <= 1 - margin + 1e-9).all()  # inside, with the margin to spare
    assert extent.max() > 1 - margin - 1e-6     # and no farther than needed: one side touches the margin
    # In front of the camera, nearer than the sample's camera.
    cam = (corners - f.position) @ f.T_world_camera[:3, :3]
    assert (cam[:, 2] > 0).all()
    assert np.linalg.norm(f.position - f.look_at) < np.linalg.norm(f.look_at)


def test_looks_from_the_sample_cameras_direction_with_its_up():
    corners = _boxes_of_a_step(0.45, offset=(0.1, 0.07))
    f = frame_points(corners, np.deg2rad(50), 1.5)
    centre = (corners.min(0) + corners.max(0)) / 2
    direction = centre / np.linalg.norm(centre)
    assert np.allclose(f.T_world_camera[:3, 2], direction)  # on the ray from the sample camera to the parts
    assert np.allclose(np.cross(f.position, direction), 0, atol=1e-12)
    assert f.up @ np.array([0.0, -1.0, 0.0]) > 0.95         # up on screen stays the image's up (-y)
    R = f.T_world_camera[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_a_single_point_and_bad_input():
    f = frame_points(np.array([[0.0, 0.0, 0.4]]), 0.8, 1.0)
    assert np.allclose(f.look_at, (0, 0, 0.4)) and np.linalg.norm(f.position - f.look_at) > 0
    with pytest.raises(ValueError, match="at least one finite"):
        frame_points(np.zeros((0, 3)), 0.8, 1.0)
    with pytest.raises(ValueError, match="out of range"):
        frame_points(np.ones((2, 3)), 0.8, 1.0, margin=1.5)


def test_framed_into_the_part_left_of_the_control_panel():
    """viser's panel covers the canvas's right: the boxes land in the visible left share, margins kept."""
    corners = _boxes_of_a_step(0.5)
    height, aspect, visible, margin = 760, 1100 / 760, 700 / 1100, 0.15
    width = round(height * aspect)
    f = frame_points(corners, np.deg2rad(45), aspect, margin=margin, visible_width=visible)
    uv = project(f, corners, width, height)
    left, right = 0.0, visible * width
    half_w = (right - left) / 2
    assert (uv[:, 0] >= left + margin * half_w * 0.8).all() and (uv[:, 0] <= right - margin * half_w * 0.8).all()
    assert (np.abs(uv[:, 1] - height / 2) <= (1 - margin) * height / 2 + 1e-6).all()
    centre_uv = project(f, [(corners.min(0) + corners.max(0)) / 2], width, height)[0]
    assert abs(centre_uv[0] - right / 2) < 1.0  # the parts' centre in the middle of what is visible


class _Camera:
    """A viser camera handle as the placer sees it: setters record what is sent to the browser;
    ``report`` is the browser's camera message (viser replaces the handle's state with it)."""

    def __init__(self) -> None:
        self.fov, self.up_direction, self.position, self.look_at = 0.8, (0.0, 0.0, 1.0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
        self.sent: list[tuple] = []

    def __setattr__(self, name, value) -> None:
        if name == "position" and hasattr(self, "sent"):
            self.sent.append(tuple(value))
        object.__setattr__(self, name, value)

    def report(self, position, look_at=None) -> None:
        object.__setattr__(self, "position", tuple(position))
        if look_at is not None:
            object.__setattr__(self, "look_at", tuple(look_at))


def test_the_placer_sends_again_until_the_browser_reports_the_placed_camera():
    from pvra_viz.viewer.framing import CameraPlacer, Framing

    camera = _Camera()
    placer = CameraPlacer(camera)
    f = Framing.looking_at((0.03, 0.006, 0.094), (0.0, 0.0, 0.3), up=(0.0, -1.0, 0.0), fov_y=0.7)
    np.testing.assert_allclose(f.T_world_camera[:3, 2], (np.array([0, 0, 0.3]) - f.position) / np.linalg.norm(np.array([0, 0, 0.3]) - f.position))
    placer.place(f)
    assert len(camera.sent) == 1 and not placer.confirmed()
    # The browser converted it with the old up direction: (x, y, z) came back as (x, -z, y).
    x, y, z = f.position
    camera.report((x, -z, y))
    placer.reported(camera)
    assert len(camera.sent) == 2 and np.allclose(camera.sent[-1], f.position)  # sent again
    camera.report(f.position)
    placer.reported(camera)
    assert placer.confirmed(f)
    camera.report((0.5, 0.5, 0.5))  # the user's orbit afterwards: never fought
    placer.reported(camera)
    assert len(camera.sent) == 2 and placer.confirmed(f)


def test_a_camera_at_the_origin_that_landed_rotated_is_sent_again():
    """The Annotate view puts the camera at the frame's origin looking down +z: the rotated landing
    keeps the position (0, 0, 0), so only the point it looks at tells it (CI, 2026-12-23: a click
    computed for the frame's camera fell 1967 px to the right)."""
    from pvra_viz.viewer.framing import CameraPlacer, Framing

    camera = _Camera()
    placer = CameraPlacer(camera)
    f = Framing.looking_at((0.0, 0.0, 0.0), (0.0, 0.0, 0.5), up=(0.0, -1.0, 0.0))
    placer.place(f)
    x, y, z = f.look_at
    camera.report((0.0, 0.0, 0.0), look_at=(x, -z, y))  # (x, y, z) -> (x, -z, y), as seen
    placer.reported(camera)
    assert not placer.confirmed() and len(camera.sent) == 2 and np.allclose(camera.look_at, f.look_at)
    camera.report((0.0, 0.0, 0.0), look_at=f.look_at)
    placer.reported(camera)
    assert placer.confirmed(f)


def test_the_placer_gives_up_after_a_few_resends_and_a_new_placement_wins():
    from pvra_viz.viewer.framing import CameraPlacer, Framing

    camera = _Camera()
    placer = CameraPlacer(camera)
    first = Framing.looking_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), up=(0.0, -1.0, 0.0))
    placer.place(first)
    for i in range(10):
        camera.report((1.0 + i, 0.0, 0.0))
        placer.reported(camera)
    assert len(camera.sent) == 1 + CameraPlacer.RESENDS and not placer.confirmed()
    second = Framing.looking_at((0.0, 0.1, 0.0), (0.0, 0.0, 1.0), up=(0.0, -1.0, 0.0))
    placer.place(second)
    camera.report(second.position)
    placer.reported(camera)
    assert placer.confirmed(second) and not placer.confirmed(first)


def test_the_follower_stops_following_on_a_users_move_or_another_placement():
    from pvra_viz.viewer.framing import CameraFollower, CameraPlacer, Framing

    camera = _Camera()
    placer = CameraPlacer(camera)
    follower = CameraFollower(placer)
    f = Framing.looking_at((0.0, 0.0, 0.1), (0.0, 0.0, 0.5), up=(0.0, -1.0, 0.0))
    follower.framing, follower.follow = f, True
    placer.place(f)
    camera.report((9.0, 9.0, 9.0))  # a report from before the framing arrived: not the user's
    placer.reported(camera), follower.camera_moved(camera)
    assert follower.follow and not follower.confirmed
    camera.report(f.position)
    placer.reported(camera), follower.camera_moved(camera)
    assert follower.follow and follower.confirmed
    camera.report((0.0, 0.05, 0.1))  # the user's move
    placer.reported(camera), follower.camera_moved(camera)
    assert not follower.follow
    follower.follow = True  # Frame target again, then View from camera places elsewhere
    placer.place(Framing.looking_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), up=(0.0, -1.0, 0.0)))
    follower.camera_moved(camera)
    assert not follower.follow
