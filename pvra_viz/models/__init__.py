"""The PVRA network in pure torch (no compiled extension, so it runs wherever torch runs).

- ``config``: named presets (``small`` for 2 CPU cores, ``paper`` for GPUs) of one architecture.
- ``preprocess``: one RGB-D sample -> the network's input (table plane removed, N points
  sampled, normals, the resized RGB image); the same code at training and inference.
- ``targets``: training targets (roles, canonicalised keypoint offsets).
- ``pointnet``: farthest point sampling, kNN grouping, set abstraction, feature propagation.
- ``network``: the RGB stream, the point stream, dense fusion and the SEG / KpOF / AKpOF heads.
- ``loss``, ``data`` (training views and batches), ``checkpoint`` (weights_only files).

Nothing here imports anything above it (predictors, metrics, the viewer): ``pvra_viz.predictors.pvra``
turns a checkpoint into a Predictor, and the training loop that validates through it is
:mod:`pvra_viz.training`.
"""
