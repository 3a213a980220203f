"""Training PVRA: the loop (``trainer``, one device or torchrun) and its per-epoch validation
(``validation``) through the real inference path.

It drives the network (:mod:`pvra_viz.models`), a predictor on its weights
(:mod:`pvra_viz.predictors`) and the scores (:mod:`pvra_viz.metrics`), so it sits above all three;
only ``pvra-viz train`` imports it.
"""
