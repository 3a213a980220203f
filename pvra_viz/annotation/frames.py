"""The frames of a BOP dataset as the annotation sees them: every image of every scene (scene id =
assembly step), annotated or not, with its colour, depth and intrinsics; no labels or poses (the
PoseStore holds those). The BOP reader refuses an image without poses; this one does not."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvra_viz import geometry
from pvra_viz.datasets import files
from pvra_viz.datasets.sample import DatasetError, SampleError


@dataclass
class Frame:
    """One image to annotate (what Snap and the depth agreement read of a sample)."""

    id: str          # '<scene:06d>/<im:06d>', as the BOP reader names samples
    step: int
    image: int
    kit: object
    rgb: np.ndarray | None  # None where it was read without its colour (Recording.frame(colour=False))
    depth_m: np.ndarray
    K: np.ndarray
    scene: Path
    T_world_cam: np.ndarray | None = None  # the camera's pose (scene_camera.json's cam_R_w2c / cam_t_w2c), if given


class Recording:
    """A BOP dataset's scenes and images. ``kit``: a Kit (default: the dataset's kit.json)."""

    def __init__(self, root: str | Path, kit=None, split: str | None = None) -> None:
        from pvra_viz.datasets.bop import KIT_FILE, PREFERRED_SPLITS, _IMG_RE, _scene_dirs, find_splits
        from pvra_viz.kits.spec import KitError, load_spec

        self.root = Path(root)
        splits = find_splits(self.root)
        split = split or next((s for s in PREFERRED_SPLITS if s in splits), splits[0] if splits else None)
        if split is None or split not in splits:
            raise DatasetError(f"{self.root}: no BOP split with <scene:06d>/ folders (splits found: "
                               f"{', '.join(splits) or 'none'})")
        self.split = split
        if kit is None:
            try:
                kit = load_spec(self.root / KIT_FILE)
            except KitError as e:
                raise DatasetError(f"{self.root}: cannot load its kit ({KIT_FILE}): {e}") from None
        self.kit = kit
        self.scenes: dict[int, Path] = {}
        self.images: dict[int, list[int]] = {}
        for scene in _scene_dirs(self.root / split):
            step = int(scene.name)
            if not 1 <= step <= kit.n_steps:
                continue
            names = set()
            for p in (scene / "rgb").iterdir() if (scene / "rgb").is_dir() else ():
                m = _IMG_RE.match(p.name)
                if m:
                    names.add(int(m.group(1)))
            self.scenes[step], self.images[step] = scene, sorted(names)
        if not self.scenes:
            raise DatasetError(f"{self.root / split}: no scene is an assembly step of kit '{kit.name}' "
                               f"(steps 1..{kit.n_steps})")
        self.steps = sorted(self.scenes)
        self._cameras: dict[int, dict] = {}

    def frame(self, step: int, image: int, colour: bool = True) -> Frame:
        """The image's colour, depth (metres) and intrinsics; SampleError naming the file otherwise.
        ``colour=False``: the colour image is not decoded (``rgb`` is None, and the depth image is
        not checked against its size): what propagation and Snap need, which read only the depth."""
        scene = self.scenes[step]
        if step not in self._cameras:
            cameras = files.read_json(scene / "scene_camera.json", "scene_camera.json")
            if not isinstance(cameras, dict):
                raise SampleError(f"{scene / 'scene_camera.json'}: expected an object keyed by image id, "
                                  f"got {type(cameras).__name__}")
            self._cameras[step] = cameras
        cam = self._cameras[step].get(str(image))
        where = f"{scene / 'scene_camera.json'} image {image}"
        if cam is None:
            raise SampleError(f"{where}: missing (every image needs its cam_K and depth_scale)")
        K = files.intrinsics(cam, "cam_K", where)
        scale = files.number(cam, "depth_scale", where)
        rgb_path = next((p for p in (scene / "rgb" / f"{image:06d}.png", scene / "rgb" / f"{image:06d}.jpg")
                         if p.is_file()), scene / "rgb" / f"{image:06d}.png")
        rgb = files.rgb_from_decoded(files.decode_image(rgb_path, "RGB image"), rgb_path) if colour else None
        depth_path = scene / "depth" / f"{image:06d}.png"
        decoded = files.decode_image(depth_path, "depth image")
        depth = files.depth_from_decoded(decoded, depth_path, rgb.shape[:2] if colour else decoded.shape[:2], scale,
                                         like=rgb_path)
        T_world_cam = None
        if isinstance(cam, dict) and "cam_R_w2c" in cam:  # BOP's w2c maps the world into the camera
            T_world_cam = geometry.invert_T(files.pose_mm(cam, "cam_R_w2c", "cam_t_w2c", where))
        return Frame(f"{step:06d}/{image:06d}", step, image, self.kit, rgb, depth, K, scene, T_world_cam)
