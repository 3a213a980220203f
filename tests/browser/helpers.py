"""Pixel and camera helpers for the browser tests (what a person would see)."""

from __future__ import annotations

import time

import numpy as np


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of an OpenCV-convention camera (x right, y down, z forward) at
    ``position`` looking at ``target``, as viser's get_render wants them."""
    from scipy.spatial.transform import Rotation

    position = np.asarray(position, float)
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], 1)
    qx, qy, qz, qw = Rotation.from_matrix(R_world_cam).as_quat()
    return np.array([qw, qx, qy, qz]), position


def project(points_world, wxyz, position, fov_rad: float, height: int, width: int) -> np.ndarray:
    """Pixel (u, v) of world points in a render made with the same camera."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = wxyz
    R_world_cam = Rotation.from_quat([x, y, z, w]).as_matrix()
    p_cam = (np.asarray(points_world, float) - position) @ R_world_cam
    f = (height / 2) / np.tan(fov_rad / 2)
    return np.stack([f * p_cam[:, 0] / p_cam[:, 2] + width / 2, f * p_cam[:, 1] / p_cam[:, 2] + height / 2], 1)


def render(session, height: int = 480, width: int = 640, camera=None, fov_rad: float = 0.8,
           settle_s: float = 0.3) -> np.ndarray:
    """What the browser draws, (H, W, 3) uint8. A small frame first: it returns once the browser has
    taken every message sent before it, and ``settle_s`` gives what those start off the frame
    (geometry uploads) time to land, so the frame judged is the scene as sent; small, because a
    software-rendered frame of the whole page costs seconds and the first one is thrown away."""
    kwargs = {}
    if camera is not None:
        kwargs = {"wxyz": camera[0], "position": camera[1], "fov": fov_rad}
    session.client.get_render(max(height // 8, 16), max(width // 8, 16), transport_format="png", timeout=60, **kwargs)
    time.sleep(settle_s)
    img = session.client.get_render(height, width, transport_format="png", timeout=60, **kwargs)
    return img[..., :3] if img.shape[-1] == 4 else img


def hue_mask(img: np.ndarray, rgb: tuple[int, int, int], hue_tol_deg: float = 10.0, min_sat: float = 0.35,
             min_val: float = 0.15) -> np.ndarray:
    """Pixels whose hue is that of ``rgb`` (shading changes brightness, not hue)."""
    import cv2

    hsv = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2HSV_FULL).astype(float)
    ref = cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2HSV_FULL).astype(float)[0, 0]
    dh = np.abs(hsv[..., 0] - ref[0]) * 360 / 256
    dh = np.minimum(dh, 360 - dh)
    return (dh <= hue_tol_deg) & (hsv[..., 1] / 255 >= min_sat) & (hsv[..., 2] / 255 >= min_val)


class BrowserCamera:
    """Where the browser last said its camera is.

    viser's ``client.camera`` takes a position the server sets at once, before the browser has
    moved (or has even received it); its ``on_update`` callbacks run on the browser's own reports
    only. A test that waits for the browser to show a framing waits on this, not on the handle.
    Make one right after the page opens, before the camera is moved."""

    def __init__(self, session) -> None:
        self.position: np.ndarray | None = None
        self.reports = 0
        self.placer = session.camera_placer  # the app's own account of the same reports
        session.client.camera.on_update(self._heard)

    def _heard(self, camera) -> None:
        self.position = np.array(camera.position, float)
        self.reports += 1

    def at(self, position, tol_m: float = 1e-3) -> bool:
        p = self.position
        return p is not None and position is not None and float(np.linalg.norm(p - np.asarray(position, float))) < tol_m


def wait_until(predicate, timeout_s: float = 10.0, what="condition"):
    """``predicate()``'s first true value within ``timeout_s``; else TimeoutError saying ``what``
    (a string, or a function that describes the state at the time of the failure)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise TimeoutError(f"timed out after {timeout_s} s waiting for {what() if callable(what) else what}")


def set_slider(page, label: str, key: str = "End") -> None:
    """Move the slider labelled ``label`` with the keyboard, as a person would."""
    for_id = page.locator(f'label:text-is("{label}")').first.get_attribute("for")
    thumb = page.locator(f'[id="{for_id}"] [role="slider"]')
    thumb.focus()
    page.keyboard.press(key)


def input_for(page, label: str):
    """The input next to a GUI label (viser's text inputs are not tied to their label's ``for``)."""
    return page.locator(f"xpath=//label[normalize-space(text())='{label}']/ancestor::div[.//input][1]//input").first
