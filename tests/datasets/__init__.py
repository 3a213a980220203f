"""Tests of pvra_viz.datasets."""
