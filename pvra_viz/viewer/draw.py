"""Drawing primitives shared by the panels: meshes at poses, boxes as 12 edges, legends.

Everything takes a viser ``SceneApi`` (a client's or the server's scene) and transforms
named ``T_world_x`` (world = the frame the panel draws in).
"""

from __future__ import annotations

import html

import numpy as np
import trimesh
import viser

from pvra_viz import geometry


def set_pose(handle, T_world_x: np.ndarray) -> None:
    """Place a scene node: viser wants a (w, x, y, z) quaternion and a position."""
    handle.wxyz = geometry.wxyz_from_matrix(T_world_x[:3, :3])
    handle.position = T_world_x[:3, 3]


def add_mesh(scene: viser.SceneApi, name: str, mesh: trimesh.Trimesh, T_world_part: np.ndarray,
             color: tuple[int, int, int], opacity: float | None = None, visible: bool = True) -> viser.MeshHandle:
    """A mesh (vertices in its own frame, metres) placed at T_world_part."""
    return scene.add_mesh_simple(
        name,
        np.asarray(mesh.vertices, dtype=np.float32),
        np.asarray(mesh.faces, dtype=np.uint32),
        color=color,
        opacity=opacity,
        # Front faces only, also when see-through: a double-sided transparent mesh is drawn in two
        # passes, and a software-rendered tab (no GPU) spent a core on five such CAD overlays.
        side="front",
        wxyz=geometry.wxyz_from_matrix(T_world_part[:3, :3]),
        position=T_world_part[:3, 3],
        visible=visible,
    )


def add_box(scene: viser.SceneApi, name: str, corners_world: np.ndarray, color: tuple[int, int, int],
            dashed: bool = False, thickness_px: float = 2.5, visible: bool = True) -> viser.LineSegmentsHandle:
    """An oriented box as its 12 edges (viser's own wireframe box draws triangle diagonals).

    Ground truth is dashed so that a prediction can be drawn solid in the same colour.
    """
    segments = geometry.box_edge_segments(corners_world)
    if dashed:
        segments = geometry.dash_segments(segments)
    return scene.add_line_segments(
        name, segments.astype(np.float32), colors=color, thickness=thickness_px, thickness_units="screen", visible=visible
    )


def legend_html(entries: list[tuple[str, str, str]]) -> str:
    """HTML legend; entries are (hex colour, label, style) with style 'fill', 'solid' or 'dashed'."""
    rows = []
    for colour, label, style in entries:
        if style == "fill":
            swatch = f'<span style="display:inline-block;width:12px;height:12px;background:{colour};border-radius:2px"></span>'
        else:
            swatch = (f'<span style="display:inline-block;width:22px;height:0;border-top:3px {style} {colour};'
                      'vertical-align:middle"></span>')
        rows.append(f'<div style="margin:2px 0;font-size:0.85em">{swatch}&nbsp;{html.escape(label)}</div>')
    return '<div style="padding:0 0.5em">' + "".join(rows) + "</div>"
