"""A camera pose that frames a set of 3D boxes (no viser here: plain geometry, unit-tested).

The Dataset and Failures views draw a sample in its optical camera frame (x right, y down, z
forward). The sample's own camera sees the whole table, so the parts under study are a few
dozen pixels wide; :func:`frame_points` keeps the sample camera's viewing direction (from the
origin towards the parts) and its up vector, and moves the camera along that ray until every
box corner projects inside the view with a margin. The result is ``T_world_camera`` in the same
OpenCV convention (camera z forward, y down), ``world`` being the sample's camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_MARGIN = 0.15    # each side of the view keeps this share of its half-extent free
CONTROL_PANEL_PX = 400   # viser's control panel (control_width="large") covers this much of the canvas's right side
MIN_DISTANCE_M = 0.02    # never closer to the boxes' centre than this (a zero-size set of points)


def _right_down(z: np.ndarray, up) -> tuple[np.ndarray, np.ndarray]:
    """The x (right) and y (down) axes of an OpenCV camera looking along the unit vector ``z`` with
    ``up`` up on screen (any perpendicular when it looks straight along ``up``)."""
    down = -np.asarray(up, float)
    down = down - z * (down @ z)
    if np.linalg.norm(down) < 1e-9:
        down = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    down /= np.linalg.norm(down)
    return np.cross(down, z), down  # x = y cross z: right-handed (x right, y down, z forward)


@dataclass(frozen=True)
class Framing:
    T_world_camera: np.ndarray   # (4, 4), OpenCV camera axes (z forward, y down)
    look_at: np.ndarray          # (3,) the framed centre, on the camera's z axis
    fov_y: float | None          # radians, the vertical field of view it was computed for (None: keep the tab's)

    @staticmethod
    def looking_at(position, look_at, up, fov_y: float | None = None) -> "Framing":
        """The camera at ``position`` looking at ``look_at`` with ``up`` up on screen (world frame)."""
        position, look_at = np.asarray(position, float), np.asarray(look_at, float)
        z = look_at - position
        right, down = _right_down(z / np.linalg.norm(z), up)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, z / np.linalg.norm(z), position
        return Framing(T, look_at, fov_y)

    @property
    def position(self) -> np.ndarray:
        return self.T_world_camera[:3, 3]

    @property
    def up(self) -> np.ndarray:
        """The world direction that is up on screen (minus the camera's y)."""
        return -self.T_world_camera[:3, 1]


def frame_points(points_world: np.ndarray, fov_y: float, aspect: float, margin: float = DEFAULT_MARGIN,
                 view_from: np.ndarray | None = None, up_hint: np.ndarray = np.array([0.0, -1.0, 0.0]),
                 visible_width: float = 1.0) -> Framing:
    """The pose of a pinhole camera (vertical field of view ``fov_y``, width / height ``aspect``)
    that sees every point inside its image with ``margin`` to spare, looking from ``view_from``
    (default: the world origin, i.e. the sample's camera) towards the points' bounding-box centre.

    The distance is the smallest that fits: for a point at offset o from the centre, with the
    camera at ``centre - t * d``, its depth is ``o.d + t`` and it fits when
    ``|o.r| <= tan_x * (o.d + t)`` and ``|o.u| <= tan_y * (o.d + t)``: ``t`` is the largest of those
    bounds, solved in closed form.

    ``visible_width``: the share of the image's width, from the left, that is not hidden (viser's
    control panel floats over the right of the canvas): the points are framed into that part, the
    camera moved sideways (same direction) so that their centre sits in its middle."""
    pts = np.asarray(points_world, float).reshape(-1, 3)
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise ValueError("frame_points needs at least one finite 3D point")
    if not 0 < fov_y < np.pi or aspect <= 0 or not 0 <= margin < 1 or not 0 < visible_width <= 1:
        raise ValueError(f"fov_y {fov_y} (0..pi), aspect {aspect} (> 0), margin {margin} (0..1) or visible_width "
                         f"{visible_width} (0..1] out of range")
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    origin = np.zeros(3) if view_from is None else np.asarray(view_from, float)
    d = centre - origin
    if np.linalg.norm(d) < 1e-9:
        d = np.array([0.0, 0.0, 1.0])
    d /= np.linalg.norm(d)
    right, down = _right_down(d, up_hint)
    tan_y = np.tan(fov_y / 2) * (1 - margin)
    tan_x = np.tan(fov_y / 2) * aspect * visible_width * (1 - margin)
    o = pts - centre
    t = float(np.max(np.maximum(np.abs(o @ right) / tan_x, np.abs(o @ down) / tan_y) - o @ d))
    t = max(t, MIN_DISTANCE_M)
    # The visible part's middle is (1 - visible_width) half-widths left of the image centre: at the
    # centre's depth t that is this many metres; moving the camera right by it puts the centre there.
    shift = right * t * np.tan(fov_y / 2) * aspect * (1 - visible_width)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, d, centre - t * d + shift
    return Framing(T, centre + shift, float(fov_y))


def project(framing: Framing, points_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel coordinates of world points in a ``width`` x ``height`` image of the framed
    camera (square pixels, principal point at the centre): how a test checks a framing."""
    pts = np.asarray(points_world, float).reshape(-1, 3)
    T_camera_world = np.linalg.inv(framing.T_world_camera)
    cam = pts @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    f = (height / 2) / np.tan(framing.fov_y / 2)
    return np.stack([width / 2 + f * cam[:, 0] / cam[:, 2], height / 2 + f * cam[:, 1] / cam[:, 2]], axis=1)


def apply_to_camera(camera, framing: Framing) -> None:
    """Move a viser camera handle (anything with fov, up_direction, position, look_at) to a framing.
    viser's position setter drags look_at along with it: position first, then look_at."""
    if framing.fov_y is not None:
        camera.fov = framing.fov_y
    camera.up_direction = tuple(float(v) for v in framing.up)
    camera.position = tuple(float(v) for v in framing.position)
    camera.look_at = tuple(float(v) for v in framing.look_at)


def step_parts_points(sample) -> np.ndarray | None:
    """The box corners (camera frame) of a sample's step target and base, None without their poses."""
    kit = sample.kit
    st = kit.step(sample.step)
    corners = [kit.parts[n].bbox_corners @ sample.T_cam_part[n][:3, :3].T + sample.T_cam_part[n][:3, 3]
               for n in (st.target, st.base) if n in sample.T_cam_part]
    return np.concatenate(corners) if corners else None


def sample_framing(sample, aspect: float | None = None, margin: float = DEFAULT_MARGIN,
                   visible_width: float = 1.0) -> Framing | None:
    """The framing of a sample's target and base, at the sample camera's field of view."""
    points = step_parts_points(sample)
    if points is None:
        return None
    h, w = sample.depth_m.shape
    fov_y = float(2 * np.arctan2(h / 2, sample.K[1, 1]))
    return frame_points(points, fov_y, aspect or w / h, margin=margin, visible_width=visible_width)


def camera_aspect(camera, default: float) -> float:
    """A viser camera's canvas width / height, or ``default`` before the browser has said it."""
    try:
        return float(camera.aspect) or default
    except (AssertionError, ZeroDivisionError, AttributeError):
        return default


def visible_share(camera) -> float:
    """The share of a viser canvas's width left of the control panel (1.0 before the browser has
    said its size; at least half: a narrow window shows the panel over the scene anyway)."""
    try:
        width = float(camera.image_width)
    except (AssertionError, AttributeError, TypeError):
        return 1.0
    return 1.0 if width <= 0 else float(np.clip((width - CONTROL_PANEL_PX) / width, 0.5, 1.0))


def camera_framing(camera, sample) -> Framing | None:
    """The framing of a sample's parts for a viser camera: its canvas's shape, left of the panel."""
    h, w = sample.depth_m.shape
    return sample_framing(sample, camera_aspect(camera, w / h), visible_width=visible_share(camera))


def _near(position, framing: Framing, tol_m: float) -> bool:
    return float(np.linalg.norm(np.asarray(position, float) - framing.position)) < tol_m


def _at(camera, framing: Framing, tol_m: float) -> bool:
    """The camera is at the framing: its position *and* the point it looks at. A position alone
    misses a camera that landed rotated about the origin (the Annotate view's camera sits at the
    frame's origin, which a rotation leaves where it is)."""
    return _near(camera.position, framing, tol_m) and \
        float(np.linalg.norm(np.asarray(camera.look_at, float) - framing.look_at)) < tol_m


class CameraPlacer:
    """Puts a tab's camera where a view wants it and sees that the browser got there: one per
    tab, shared by every view (the last placement wins).

    The browser applies a camera message at once, converting it with the scene's up direction as
    it stands, while an up-direction change (each view switch sends one) takes effect a frame
    later: a camera sent with a switch lands rotated (seen: the position (x, y, z) reported back as
    (x, -z, y) after +z -> -y up), and stays there. So until the browser reports the placed
    camera (its position and the point it looks at: a camera at the origin keeps its position when
    it lands rotated), a report from elsewhere sends it again, a few times at most (a report from before the
    placement costs one). :meth:`reported` goes on the camera's ``on_update``, which runs on the
    browser's reports only."""

    TOLERANCE_M = 1e-3
    RESENDS = 3

    def __init__(self, camera) -> None:
        self.camera = camera
        self.framing: Framing | None = None
        self._confirmed = False
        self._resends = 0
        self._reported_at: np.ndarray | None = None  # where the browser last said its camera is

    def confirmed(self, framing: Framing | None = None) -> bool:
        """The browser has reported its camera at the last placement (and it is ``framing``, if given)."""
        return self._confirmed and (framing is None or framing is self.framing)

    def place(self, framing: Framing) -> None:
        # A placement where the browser already is sends nothing (viser sends changed values
        # only), so no report would ever confirm it: it is confirmed at once (two views framing
        # the same sample, one after the other).
        here = self._reported_at is not None and _near(self._reported_at, framing, self.TOLERANCE_M) \
            and np.allclose(np.asarray(self.camera.look_at, float), framing.look_at, atol=self.TOLERANCE_M)
        self.framing, self._confirmed, self._resends = framing, here, self.RESENDS
        apply_to_camera(self.camera, framing)

    def reported(self, camera) -> None:
        """One camera report from the browser."""
        self._reported_at = np.asarray(camera.position, float)
        f = self.framing
        if f is None or self._confirmed:
            return
        if _at(camera, f, self.TOLERANCE_M):
            self._confirmed = True
        elif self._resends > 0:
            self._resends -= 1
            apply_to_camera(camera, f)


class CameraFollower:
    """Frames each new sample's parts unless the user has moved the camera since the last framing.

    A browser reports its camera after every change, ours included: the first report at the framed
    position confirms it (the :class:`CameraPlacer` sends it again until then); a later report
    elsewhere is the user's (orbit, zoom or pan all move the position), as is another view's or
    button's placement. Holds no lock while anything waits; its fields are single writes."""

    def __init__(self, placer: CameraPlacer) -> None:
        self.placer = placer
        self.camera = placer.camera
        self.follow = True
        self.framing: Framing | None = None

    @property
    def confirmed(self) -> bool:
        """The browser has shown this follower's last framing (reported its camera there)."""
        return self.placer.confirmed(self.framing)

    def frame(self, sample) -> Framing | None:
        """Frame ``sample``'s target and base now, and follow the next samples again."""
        if sample is None:
            return None
        f = camera_framing(self.camera, sample)
        if f is None:
            return None
        self.follow, self.framing = True, f
        self.placer.place(f)
        return f

    def sample_shown(self, sample) -> None:
        if self.follow:
            self.frame(sample)

    def camera_moved(self, camera) -> None:
        """The camera's ``on_update``: a report away from a confirmed framing is the user's move."""
        f = self.framing
        if f is None or not self.follow:
            return
        if self.placer.framing is not f:
            self.follow = False  # another placement (View from camera, another view) took the camera
        elif self.confirmed and not _near(camera.position, f, CameraPlacer.TOLERANCE_M):
            self.follow = False  # the user moved it: switches keep their camera until Frame target
