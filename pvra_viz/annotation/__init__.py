"""Annotating poses in recorded frames: Snap (a dropped pose fitted to the depth), the depth
agreement of a pose, and checking the labels of a dataset by both."""
