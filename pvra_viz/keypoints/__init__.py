"""Keypoints of CAD parts: FPS sampling, exact surface queries, editing with undo, PVN3D files.

Modules (none imports viser or the viewer; the viewer depends on this package):

- :mod:`~pvra_viz.keypoints.fps`: farthest-point sampling, plain and constrained, on a surface
  sample or the mesh vertices (:class:`FPSSettings`, :func:`sample_keypoints`);
- :mod:`~pvra_viz.keypoints.surface`: exact ray hits and nearest surface points with face index
  and barycentric coordinates (:class:`MeshSurface`);
- :mod:`~pvra_viz.keypoints.annotation`: the editable keypoint set of one part, edits as
  commands with undo/redo (:class:`KeypointAnnotation`);
- :mod:`~pvra_viz.keypoints.checks`: the live quality checks;
- :mod:`~pvra_viz.keypoints.files`: farthest*.txt, corners/center/radius.txt and keypoints.json,
  atomic export, import, zip;
- :mod:`~pvra_viz.keypoints.store`: the server's shared truth across browser tabs, with drafts
  autosaved next to the export (:class:`KeypointStore`).
"""
