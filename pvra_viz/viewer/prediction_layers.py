"""The 3D layers of predictions in the Dataset view, beside the ground truth of sample_layers.

Per loaded method (its ``slot``): the predicted target box and assembly box drawn **solid** (the
ground truth is dashed), in the paper's green and red for the first method and lighter shades of
them for the next ones, and the target's CAD model at its predicted current and assembled poses.
Plus the vote inspector's nodes (votes, mean-shift modes, ground-truth keypoints), and the colours
of a method's labelled points (by predicted role, or by how the roles are confused).
Nodes are made once and moved; a toggle is one ``visible`` flip.
"""

from __future__ import annotations

import numpy as np

from pvra_viz import geometry, roles
from pvra_viz.viewer import draw

# Box colours per method slot: the paper's for the first, then lighter shades of the same hues so
# that a box still says "target" (green) or "assembly" (red); the legend names the method.
SLOT_BOX_HEX = [("#31A354", "#DE2D26"), ("#74C476", "#FB6A4A"), ("#A1D99B", "#FC9272")]
# The predicted CAD overlays: purples (no role or box colour uses them), lighter per slot.
SLOT_CAD_HEX = ["#6A51A3", "#9E9AC8", "#BCBDDC"]
CAD_OPACITY_CURRENT = 0.45
CAD_OPACITY_ASSEMBLED = 0.25
BOX_THICKNESS_PX = 3.0  # a little thicker than the dashed ground truth (2.5)
# A method's prediction on the clean input, beside the corrupted one (the Dataset view with a
# corruption chosen): the same hues this far toward white, thin, so the corrupted one stays the
# one that reads first and the clean one shows where it moved from.
CLEAN_TOWARD_WHITE = 0.55
CLEAN_THICKNESS_PX = 1.5

# Role confusion on a method's labelled points (ground truth = the labels at their pixels).
CONFUSION_CORRECT, CONFUSION_MISSED, CONFUSION_WRONG_TARGET, CONFUSION_WRONG_BASE = 0, 1, 2, 3
CONFUSION_NAMES = {CONFUSION_CORRECT: "correct", CONFUSION_MISSED: "missed (target or base called background)",
                   CONFUSION_WRONG_TARGET: "wrongly labelled target", CONFUSION_WRONG_BASE: "wrongly labelled base"}
CONFUSION_HEX = {CONFUSION_CORRECT: "#BDBDBD", CONFUSION_MISSED: "#FFD92F", CONFUSION_WRONG_TARGET: "#E7298A",
                 CONFUSION_WRONG_BASE: "#17BECF"}
CONFUSION_RGB = np.array([roles.hex_to_rgb(CONFUSION_HEX[i]) for i in range(4)], np.uint8)

# Vote inspector colours (none is a role or box colour).
VOTE_INLIER_HEX, VOTE_OUTLIER_HEX = "#6A3D9A", "#CAB2D6"
MODE_HEX, GT_KEYPOINT_HEX = "#E7298A", "#FFD700"
PREDICTION_COLOURINGS = ("predicted role", "role confusion")


def slot_box_hex(slot: int) -> tuple[str, str]:
    return SLOT_BOX_HEX[min(slot, len(SLOT_BOX_HEX) - 1)]


def slot_cad_hex(slot: int) -> str:
    return SLOT_CAD_HEX[min(slot, len(SLOT_CAD_HEX) - 1)]


def clean_box_hex(slot: int) -> tuple[str, str]:
    """The faint target and assembly box colours of a slot's prediction on the clean input."""
    def faint(hex_colour: str) -> str:
        rgb = np.array(roles.hex_to_rgb(hex_colour), float)
        return "#" + "".join(f"{int(round(c)):02X}" for c in rgb + (255 - rgb) * CLEAN_TOWARD_WHITE)

    target_hex, assembly_hex = slot_box_hex(slot)
    return faint(target_hex), faint(assembly_hex)


def role_confusion(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N,) CONFUSION_* of predicted roles against the ground-truth roles at the same points.

    A point called target that is not target is 'wrongly labelled target' (also when it is
    base); one called base that is not base is 'wrongly labelled base'; a target or base point
    called background is 'missed'."""
    predicted = np.asarray(predicted)
    truth = np.asarray(truth)
    out = np.full(predicted.shape, CONFUSION_CORRECT, np.uint8)
    out[(predicted == roles.ROLE_BACKGROUND) & (truth != roles.ROLE_BACKGROUND)] = CONFUSION_MISSED
    out[(predicted == roles.ROLE_TARGET) & (truth != roles.ROLE_TARGET)] = CONFUSION_WRONG_TARGET
    out[(predicted == roles.ROLE_BASE) & (truth != roles.ROLE_BASE)] = CONFUSION_WRONG_BASE
    return out


def predicted_points(sample, prediction) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(xyz (N, 3) float32, predicted role (N,), ground-truth role (N,)) of the points a method
    labelled, or None when it gave no roles. Points it did not send are back-projected from the
    sample's depth at their pixels."""
    if prediction is None or prediction.role is None or prediction.pixel is None:
        return None
    pixel = np.asarray(prediction.pixel, np.int64)
    truth = sample.roles().reshape(-1)[pixel]
    if prediction.xyz is not None:
        xyz = np.asarray(prediction.xyz, np.float32)
    else:
        from pvra_viz.datasets.sample import backproject

        v, u = np.divmod(pixel, sample.width)
        xyz = backproject(sample.K, u, v, sample.depth_m.reshape(-1)[pixel])
    return xyz, np.asarray(prediction.role), truth


def points_colours(mode: str, predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of a method's points: by predicted role (background grey) or by confusion."""
    if mode == "predicted role":
        return roles.ROLE_RGB[np.clip(predicted, 0, 2)]
    if mode == "role confusion":
        return CONFUSION_RGB[role_confusion(predicted, truth)]
    raise ValueError(f"unknown prediction colouring {mode!r}; choose from {PREDICTION_COLOURINGS}")


class PredictionLayers:
    """Scene nodes of the predictions of one browser tab, under ``{root}/predictions``."""

    def __init__(self, scene, root: str) -> None:
        self.scene = scene
        self.root = f"{root}/predictions"
        self.frame = scene.add_frame(self.root, show_axes=False)
        self.method_frames: dict[int, dict[str, object]] = {}   # slot -> {"boxes": frame, "cad": frame}
        self.boxes: dict[tuple[int, str], object] = {}
        self.cad: dict[tuple[int, str, str], object] = {}      # (slot, part, pose) -> mesh
        self.votes_frame = scene.add_frame(f"{self.root}/votes", show_axes=False, visible=False)
        self.vote_nodes: dict[str, object] = {}
        self.captions: dict[int, object] = {}  # slot -> the caption label beside its boxes

    def _frames(self, slot: int) -> dict[str, object]:
        if slot not in self.method_frames:
            self.method_frames[slot] = {g: self.scene.add_frame(f"{self.root}/m{slot}/{g}", show_axes=False)
                                        for g in ("boxes", "cad", "clean")}
        return self.method_frames[slot]

    def set_visible(self, slot: int, group: str, visible: bool) -> None:
        self._frames(slot)[group].visible = visible

    def set_caption(self, slot: int, text: str | None, corners_cam: np.ndarray | None) -> None:
        """The method's caption (e_step, pass / fail) as a label just above its target box, as the
        paper's figure writes it under each tile; later slots a line lower. None hides it."""
        label = self.captions.get(slot)
        if text is None or corners_cam is None:
            if label is not None:
                label.visible = False
            return
        position = np.asarray(corners_cam, float).mean(axis=0)
        position[1] = float(np.min(corners_cam[:, 1])) - 0.01 * (1 + slot)  # image up is -y
        if label is None:
            self.captions[slot] = self.scene.add_label(f"{self.root}/m{slot}/caption", text, position=position,
                                                       font_screen_scale=1.1)
        else:
            label.text, label.position, label.visible = text, position, True

    def clear(self, slot: int) -> None:
        """Hide everything a method drew on the shown input (no prediction for the shown sample, or
        it failed); its clean-input boxes have their own life (clear_clean)."""
        self.set_caption(slot, None, None)
        for key in [k for k in self.boxes if k[0] == slot and not k[1].startswith("clean_")]:
            self.boxes.pop(key).remove()
        for key, mesh in self.cad.items():
            if key[0] == slot:
                mesh.visible = False

    def set_clean_prediction(self, slot: int, part, T_cam_target: np.ndarray | None,
                             T_cam_assembled: np.ndarray | None) -> None:
        """Thin faint boxes of ``part`` at a method's poses on the clean input (None: none drawn)."""
        self._frames(slot)
        for pose_name, T, hex_colour in zip(("target", "assembly"), (T_cam_target, T_cam_assembled), clean_box_hex(slot)):
            key = (slot, f"clean_{pose_name}")
            if key in self.boxes:
                self.boxes.pop(key).remove()
            if T is not None:
                corners = geometry.transform_points(T, part.bbox_corners)
                self.boxes[key] = draw.add_box(self.scene, f"{self.root}/m{slot}/clean/{pose_name}", corners,
                                               roles.hex_to_rgb(hex_colour), thickness_px=CLEAN_THICKNESS_PX)

    def clear_clean(self, slot: int) -> None:
        self.set_clean_prediction(slot, None, None, None)

    def remove(self, slot: int) -> None:
        self.clear(slot)
        self.clear_clean(slot)
        frames = self.method_frames.pop(slot, None)
        for frame in (frames or {}).values():
            frame.remove()
        for key in [k for k in self.cad if k[0] == slot]:
            self.cad.pop(key).remove()

    def set_prediction(self, slot: int, part, T_cam_target: np.ndarray | None, T_cam_assembled: np.ndarray | None) -> None:
        """Solid boxes and CAD overlays of ``part`` (the target) at a method's two predicted poses."""
        frames = self._frames(slot)
        target_hex, assembly_hex = slot_box_hex(slot)
        for pose_name, T, hex_colour in (("target", T_cam_target, target_hex), ("assembly", T_cam_assembled, assembly_hex)):
            key = (slot, pose_name)
            if T is None:
                if key in self.boxes:
                    self.boxes.pop(key).remove()
                continue
            corners = geometry.transform_points(T, part.bbox_corners)
            self.boxes[key] = draw.add_box(self.scene, f"{self.root}/m{slot}/boxes/{pose_name}", corners,
                                           roles.hex_to_rgb(hex_colour), dashed=False, thickness_px=BOX_THICKNESS_PX)
        del frames
        for key, mesh in self.cad.items():
            if key[0] == slot and key[1] != part.name:
                mesh.visible = False
        for pose_name, T, opacity in (("current", T_cam_target, CAD_OPACITY_CURRENT),
                                      ("assembled", T_cam_assembled, CAD_OPACITY_ASSEMBLED)):
            key = (slot, part.name, pose_name)
            if T is None:
                if key in self.cad:
                    self.cad[key].visible = False
                continue
            if key not in self.cad:
                self.cad[key] = draw.add_mesh(self.scene, f"{self.root}/m{slot}/cad/{part.name}_{pose_name}", part.mesh,
                                              T, roles.hex_to_rgb(slot_cad_hex(slot)), opacity=opacity)
            draw.set_pose(self.cad[key], T)
            self.cad[key].visible = True

    # -- the vote inspector -------------------------------------------------------------------
    def set_votes(self, votes_cam: np.ndarray | None, inlier: np.ndarray | None, modes_cam: np.ndarray | None,
                  gt_keypoints_cam: np.ndarray | None, labels: list[str], radius_m: float, point_size_m: float) -> None:
        """Votes (V, 3) coloured inlier / outlier, the modes (k, 3) and ground-truth keypoints (k, 3)."""
        for name in list(self.vote_nodes):
            self.vote_nodes.pop(name).remove()
        if votes_cam is not None and len(votes_cam):
            colours = np.where(np.asarray(inlier, bool)[:, None], np.array(roles.hex_to_rgb(VOTE_INLIER_HEX), np.uint8),
                               np.array(roles.hex_to_rgb(VOTE_OUTLIER_HEX), np.uint8)).astype(np.uint8)
            self.vote_nodes["votes"] = self.scene.add_point_cloud(
                f"{self.root}/votes/points", np.asarray(votes_cam, np.float32), colours, precision="float32",
                point_size=point_size_m, point_shape="circle")
        for tag, points, hex_colour in (("mode", modes_cam, MODE_HEX), ("gt", gt_keypoints_cam, GT_KEYPOINT_HEX)):
            for i, p in enumerate([] if points is None else points):
                if not np.isfinite(p).all():
                    continue
                self.vote_nodes[f"{tag}{i}"] = self.scene.add_icosphere(
                    f"{self.root}/votes/{tag}/{i}", radius=radius_m, color=roles.hex_to_rgb(hex_colour), position=p,
                    subdivisions=1)
                if tag == "mode":
                    self.vote_nodes[f"label{i}"] = self.scene.add_label(f"{self.root}/votes/{tag}/{i}_label", labels[i],
                                                                        position=p, font_screen_scale=0.7)

    def show_votes(self, visible: bool) -> None:
        self.votes_frame.visible = visible
