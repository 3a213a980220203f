"""Propagation: the poses annotated in one image of a scene carried to its other images and snapped
there, so that a recording is annotated once, not once per frame (LabelFusion's "align once").
Each part is snapped with the others where they are (Snap's ``placed``): their points are theirs.

A part is static in the world while the camera moves, so where both images have a camera pose
(``scene_camera.json``'s ``cam_R_w2c`` / ``cam_t_w2c``) the pose is carried exactly:

    T_cam_part(dst) = inv(T_world_cam(dst)) @ T_world_cam(src) @ T_cam_part(src)

and only the fine pass of Snap runs (the error left is the camera poses' and the annotation's, a
few millimetres). An image without a camera pose starts from its neighbour's poses, the image
before it in the direction of travel (tracking), and gets the full Snap. Either way a snap that
would move a part more than ``flag_move`` x d (kept, or refused by Snap's own bound) leaves the
carried pose in place and flags the image for a look (a snap refused for another reason, with a
smaller move, leaves the carried pose unflagged unless the depth contradicts it, below): a large correction of a carried pose is more likely a wrong basin
(the part occluded, the camera pose off) than the truth, and an annotator must see it. So is a
pose the depth contradicts (it agrees on less than ``flag_agreement`` of the part's pixels that
the depth decides: :mod:`pvra_viz.annotation.quality`, occluded pixels not counted).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from pvra_viz import geometry

FLAG_MOVE_D = 0.1  # x d: a snap of a carried pose that moves the part more than this flags the image
FLAG_AGREEMENT = 0.6  # ... as does a pose the depth agrees with on less than this share of its pixels
# A pose carried through the camera poses that the depth already confirms is kept without a snap
# (most images of a recording with good camera poses): a snap could only slide it along the noise.
SETTLED_AGREEMENT = 0.9
SETTLED_COST_MM = 2.5


@dataclass
class PropagatedPose:
    """One part's pose in one image, carried there and snapped (or flagged)."""

    image: int
    part: str
    T_cam_part: np.ndarray  # what is kept: the snapped pose, or the carried one where flagged
    carried: np.ndarray     # the pose before the snap
    how: str                # "camera poses" | "previous image" (tracking)
    note: str               # the snap's note
    flagged: str | None     # why the image needs a look; None: accepted


def carry_through_cameras(T_world_cam_src: np.ndarray, T_world_cam_dst: np.ndarray,
                          T_cam_part_src: np.ndarray) -> np.ndarray:
    """The pose of a part static in the world, from the source camera's frame into the destination's."""
    return geometry.invert_T(T_world_cam_dst) @ T_world_cam_src @ T_cam_part_src


def propagation_order(images: list[int], source: int, targets: Iterable[int]) -> list[tuple[int, int]]:
    """(image, neighbour it starts from) for every target, outwards from ``source``: later images
    in increasing order, earlier ones in decreasing order, each from the one before it on its
    side (so that tracking follows the recording)."""
    wanted = set(targets) - {source}
    k = images.index(source)
    order = []
    for side in (images[k + 1:], images[:k][::-1]):
        previous = source
        for image in side:
            if image in wanted:
                order.append((image, previous))
            previous = image
    return order


@dataclass
class Propagation:
    """What :func:`propagate` did: every image's poses, and the images it could not read."""

    poses: dict[int, list[PropagatedPose]]
    errors: dict[int, str]  # image -> why it could not be read (that image's error only)

    @property
    def flagged(self) -> dict[int, list[PropagatedPose]]:
        """The images with a pose to look at, and those poses."""
        return {im: [p for p in ps if p.flagged] for im, ps in self.poses.items() if any(p.flagged for p in ps)}


def propagate(recording, snapper, step: int, source: int, poses: dict[str, np.ndarray], targets: Iterable[int],
              flag_move: float = FLAG_MOVE_D, flag_agreement: float = FLAG_AGREEMENT,
              progress: Callable[[int, int], None] | None = None) -> Propagation:
    """Every pose of ``poses`` (image ``source`` of step ``step``'s scene, camera frame, metres)
    carried to each image of ``targets`` and snapped there; ``progress(done, total)`` after each."""
    from pvra_viz.datasets.sample import SampleError

    images = recording.images[step]
    order = propagation_order(images, source, targets)
    src_frame = recording.frame(step, source, colour=False)
    reached: dict[int, dict[str, np.ndarray]] = {source: {p: np.asarray(T, float) for p, T in poses.items()}}
    cameras: dict[int, np.ndarray | None] = {source: src_frame.T_world_cam}
    out: dict[int, list[PropagatedPose]] = {}
    errors: dict[int, str] = {}
    for n, (image, neighbour) in enumerate(order):
        if progress is not None:
            progress(n, len(order))
        try:
            frame = recording.frame(step, image, colour=False)
        except SampleError as e:  # one unreadable image is that image's error
            errors[image] = str(e)
            continue
        cameras[image] = frame.T_world_cam
        if neighbour not in reached:  # its neighbour failed: start from the source instead
            neighbour = source
        exact = frame.T_world_cam is not None and cameras.get(source) is not None
        kept: dict[str, np.ndarray] = {}
        entries = []
        starts = reached[source] if exact else reached[neighbour]
        how = "camera poses" if exact else "previous image"
        carried_all = {part: carry_through_cameras(cameras[source], frame.T_world_cam, T_src) if exact else T_src
                       for part, T_src in starts.items()}
        for part, carried in carried_all.items():
            part_d = recording.kit.parts[part].diameter_m
            if exact:
                before = snapper.quality(frame, part, carried)
                if before.agreement is not None and before.agreement >= SETTLED_AGREEMENT \
                        and before.cost_mm <= SETTLED_COST_MM:
                    kept[part] = carried
                    entries.append(PropagatedPose(image, part, carried, carried, how,
                                                  f"carried, not snapped: {before.summary()}", None))
                    continue
            # The other parts where they are (snapped already, or carried): their points are theirs,
            # so a part among them (the sun gear in the housing) is not pulled onto a neighbour.
            placed = {other: kept.get(other, T_other) for other, T_other in carried_all.items() if other != part}
            snap = snapper.snap(frame, part, carried, search=not exact, placed=placed)
            before = snap.quality_given or snapper.quality(frame, part, carried)
            moved = snap.kept and not np.array_equal(snap.T_cam_part, carried)
            after = (snap.quality_snapped or snapper.quality(frame, part, snap.T_cam_part)) if moved else before
            fits_better = moved and after.cost_mm is not None and (before.cost_mm is None
                                                                   or after.cost_mm < before.cost_mm)
            flagged = None
            if exact and moved and not fits_better:
                # Carried through the camera poses, the pose is the prior: the snap replaces it only
                # where the depth fits it better (a fine pass can still slide a small part onto a
                # neighbour's points), and a snap that fits worse is no reason for a look.
                T, quality, note = carried, before, f"carried (fits the depth better than the snap: {snap.note})"
            elif snap.move_m > flag_move * part_d:  # a snap that fits better, or one Snap's own bound refused
                flagged = (f"the snap would move it {snap.move_m * 1000:.0f} mm (more than {flag_move:g} d = "
                           f"{flag_move * part_d * 1000:.0f} mm): left where it was carried")
                T, quality, note = carried, before, snap.note
            else:
                T, quality, note = (snap.T_cam_part, after, snap.note) if moved else (carried, before, snap.note)
            if flagged is None and quality.agreement is not None and quality.agreement < flag_agreement:
                flagged = f"the depth agrees with {quality.agreement:.0%} of its pixels (less than {flag_agreement:.0%})"
            kept[part] = T
            entries.append(PropagatedPose(image, part, T, carried, how, note, flagged))
        reached[image] = kept
        out[image] = entries
    if progress is not None:
        progress(len(order), len(order))
    return Propagation(out, errors)


__all__ = ["FLAG_AGREEMENT", "FLAG_MOVE_D", "PropagatedPose", "Propagation", "carry_through_cameras", "propagate", "propagation_order"]
